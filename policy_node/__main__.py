import sys

from policy_node.node import main

sys.exit(main())
