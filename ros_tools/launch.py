"""A small ``ros2 launch`` stand-in: start the node stack as processes, forward logs, stop cleanly.

Usage::

    python -m diffskill_ros.launch [stack.yaml] [--print] [--sigint-timeout S] [--sigterm-timeout S]

Without a stack file it starts ``sim_node``, ``planner_node`` and ``policy_node`` (those that exist
as ``python -m`` packages), each with ``<package>/params.yaml`` when present. A stack file::

    env: {DIFFSKILL_THREADS: "2"}        # optional, added to every child's environment
    nodes:
      - name: sim_node                    # log prefix (default: module or script stem)
        module: sim_node                  # python -m MODULE  (or script: FILE.py, or cmd: [argv])
        params_file: sim_params.yaml      # relative to the stack file; optional
        parameters: {mode: lockstep}      # -p overrides; optional
        ros_args: ["-r", "__ns:=/sim"]   # more ROS arguments; optional
        args: []                          # non-ROS arguments before --ros-args; optional
        required: true                    # its exit (any code) stops the stack; default true

Every child gets a copy of ``os.environ`` (never trimmed: the ROS wheels' bootstrap needs
``LD_LIBRARY_PATH`` and its marker together) plus ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and
the fast-discovery Fast DDS profile where unset, and ``PYTHONUNBUFFERED=1``. Each child runs in
its own session; output lines are printed as ``[name] line``. Ctrl-C / SIGINT / SIGTERM, or a
child exiting non-zero (or a required child exiting at all) stops the stack: SIGINT to every
child's process group, then SIGTERM, then SIGKILL after the timeouts. Exit status: 0 after a
clean shutdown, else the exit code of the child that brought the stack down.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ros_tools import default_ros_env

DEFAULT_NODES = ("sim_node", "planner_node", "policy_node")
_print_lock = threading.Lock()


def _say(text: str, stream=None) -> None:
    with _print_lock:
        print(text, file=stream or sys.stdout, flush=True)


@dataclass
class Child:
    """One launched process."""

    name: str
    cmd: list[str]
    required: bool = True
    proc: subprocess.Popen | None = None
    reader: threading.Thread | None = None
    reported: bool = False
    extra_env: dict[str, str] = field(default_factory=dict)


def _ros_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_ros_value(x) for x in v) + "]"
    return str(v)


def _module_exists(module: str) -> Path | None:
    spec = importlib.util.find_spec(module)
    if spec is None or not spec.submodule_search_locations:
        return None
    for loc in spec.submodule_search_locations:
        if (Path(loc) / "__main__.py").exists():
            return Path(loc)
    return None


def default_stack() -> dict[str, Any]:
    """The stack used without a file: the node packages that exist, with their params.yaml."""
    nodes = []
    for module in DEFAULT_NODES:
        where = _module_exists(module)
        if where is None:
            continue
        entry: dict[str, Any] = {"name": module, "module": module}
        if (where / "params.yaml").exists():
            entry["params_file"] = str(where / "params.yaml")
        nodes.append(entry)
    return {"nodes": nodes}


def build_children(stack: dict[str, Any], base: Path) -> list[Child]:
    """Commands for every node of a parsed stack file (paths relative to ``base``).

    Raises:
        ValueError: a malformed entry (unknown keys, no module/script/cmd).
    """
    known = {"name", "module", "script", "cmd", "params_file", "parameters", "ros_args", "args", "required", "env"}
    children, names = [], set()
    for i, node in enumerate(stack.get("nodes") or []):
        unknown = set(node) - known
        if unknown:
            raise ValueError(f"nodes[{i}]: unknown keys {sorted(unknown)}; known: {sorted(known)}")
        if sum(k in node for k in ("module", "script", "cmd")) != 1:
            raise ValueError(f"nodes[{i}]: give exactly one of module, script, cmd")
        if "module" in node:
            cmd, stem = [sys.executable, "-m", node["module"]], node["module"]
        elif "script" in node:
            script = Path(node["script"])
            script = script if script.is_absolute() else base / script
            cmd, stem = [sys.executable, str(script)], script.stem
        else:
            cmd, stem = [str(c) for c in node["cmd"]], Path(str(node["cmd"][0])).name
        cmd += [str(a) for a in node.get("args", [])]
        ros = []
        if node.get("params_file"):
            pf = Path(node["params_file"])
            ros += ["--params-file", str(pf if pf.is_absolute() else base / pf)]
        for k, v in (node.get("parameters") or {}).items():
            ros += ["-p", f"{k}:={_ros_value(v)}"]
        ros += [str(a) for a in node.get("ros_args", [])]
        if ros:
            cmd += ["--ros-args", *ros]
        name = str(node.get("name", stem))
        n, k = name, 2
        while n in names:
            n, k = f"{name}-{k}", k + 1
        names.add(n)
        children.append(Child(n, cmd, bool(node.get("required", True)),
                              extra_env={str(a): str(b) for a, b in (node.get("env") or {}).items()}))
    return children


def _forward(child: Child) -> None:
    assert child.proc is not None and child.proc.stdout is not None
    for raw in iter(child.proc.stdout.readline, b""):
        _say(f"[{child.name}] {raw.decode(errors='replace').rstrip()}")


def _signal_groups(children: list[Child], sig: int) -> None:
    for c in children:
        if c.proc is not None:
            try:
                os.killpg(c.proc.pid, sig)
            except (ProcessLookupError, PermissionError):
                pass


def _report(child: Child, shutting_down: bool) -> None:
    if child.reported or child.proc is None or child.proc.poll() is None:
        return
    child.reported = True
    rc = child.proc.returncode
    if rc == 0 or (shutting_down and rc in (-signal.SIGINT, -signal.SIGTERM, 130)):
        _say(f"[INFO] [{child.name}]: process has finished cleanly [pid {child.proc.pid}]")
    else:
        _say(f"[ERROR] [{child.name}]: process has died [pid {child.proc.pid}, exit code {rc}, "
             f"cmd '{shlex.join(child.cmd)}']")


class Launcher:
    """Starts children, supervises them and shuts the whole stack down."""

    def __init__(self, children: list[Child], env: dict[str, str], sigint_timeout: float = 5.0,
                 sigterm_timeout: float = 3.0) -> None:
        self.children, self.env = children, env
        self.sigint_timeout, self.sigterm_timeout = sigint_timeout, sigterm_timeout
        self.stop = threading.Event()
        self.signals = 0
        self.first_signal: int | None = None  # the signal that stopped the stack, if one did

    def _on_signal(self, signum, _frame) -> None:
        # No I/O here: the handler runs in the main thread between two of its bytecodes, possibly
        # while it holds _print_lock inside _say, and taking the lock again would hang forever.
        self.signals += 1
        if not self.stop.is_set():
            self.first_signal = signum
        self.stop.set()

    def run(self) -> int:
        """Run until a signal or a child's exit; return the exit status."""
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, self._on_signal)
        for c in self.children:
            c.proc = subprocess.Popen(c.cmd, env={**self.env, **c.extra_env}, stdin=subprocess.DEVNULL,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
            c.reader = threading.Thread(target=_forward, args=(c,), daemon=True)
            c.reader.start()
            _say(f"[INFO] [{c.name}]: process started with pid [{c.proc.pid}]")
        status = 0
        while not self.stop.wait(0.05):
            for c in self.children:
                rc = c.proc.poll()
                if rc is not None and (rc != 0 or c.required):
                    _report(c, False)
                    status = rc if rc > 0 else (1 if rc != 0 else 0)
                    _say(f"[INFO] [launch]: {c.name} exited ({rc}); shutting down the stack")
                    self.stop.set()
                    break
                _report(c, False)
            if all(c.proc.poll() is not None for c in self.children):
                break
        if self.first_signal is not None:
            _say(f"[WARNING] [launch]: signal {signal.Signals(self.first_signal).name} received, shutting down")
        self._shutdown()
        return status

    def _wait_all(self, timeout: float, stage: int) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end and self.signals <= stage:
            if all(c.proc.poll() is not None for c in self.children):
                return True
            time.sleep(0.02)
        return all(c.proc.poll() is not None for c in self.children)

    def _shutdown(self) -> None:
        alive = [c for c in self.children if c.proc.poll() is None]
        stage = self.signals
        if alive:
            _signal_groups(alive, signal.SIGINT)
            if not self._wait_all(self.sigint_timeout, stage + 1):
                _say("[WARNING] [launch]: sending SIGTERM to processes still running")
                _signal_groups(alive, signal.SIGTERM)
                if not self._wait_all(self.sigterm_timeout, stage + 2):
                    _say("[ERROR] [launch]: sending SIGKILL to processes still running")
        # Sweep every group (also grandchildren of children that already exited).
        _signal_groups(self.children, signal.SIGKILL)
        for c in self.children:
            c.proc.wait()
            if c.reader is not None:
                c.reader.join(timeout=2.0)
            _report(c, True)


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    p = argparse.ArgumentParser(prog="python -m diffskill_ros.launch", description=__doc__.split("\n")[0])
    p.add_argument("stack", nargs="?", help="stack YAML (default: the node packages that exist)")
    p.add_argument("--print", action="store_true", help="print the commands and exit")
    p.add_argument("--sigint-timeout", type=float, default=5.0)
    p.add_argument("--sigterm-timeout", type=float, default=3.0)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    if args.stack:
        path = Path(args.stack)
        stack, base = yaml.safe_load(path.read_text()) or {}, path.resolve().parent
    else:
        stack, base = default_stack(), Path.cwd()
    try:
        children = build_children(stack, base)
    except ValueError as exc:
        _say(f"[ERROR] [launch]: {exc}", sys.stderr)
        return 2
    if not children:
        _say("[ERROR] [launch]: nothing to launch", sys.stderr)
        return 2
    env = default_ros_env()
    env.update({str(k): str(v) for k, v in (stack.get("env") or {}).items()})
    env["PYTHONUNBUFFERED"] = "1"
    if args.print:
        for c in children:
            print(f"{c.name}: {shlex.join(c.cmd)}")
        return 0
    return Launcher(children, env, args.sigint_timeout, args.sigterm_timeout).run()


if __name__ == "__main__":
    sys.exit(main())
