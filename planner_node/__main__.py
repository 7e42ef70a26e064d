import sys

from planner_node.node import main

sys.exit(main())
