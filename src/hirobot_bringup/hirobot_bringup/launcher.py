"""A small process launcher for the hirobot graph, for machines without ``ros2 launch``.

Each node runs in its own process and process group, started like ``ros2 run`` with the graph's
parameter file. Output is prefixed with the node name. On Ctrl-C (SIGINT) or SIGTERM every node gets
SIGINT, then SIGTERM, then SIGKILL after timeouts; children also get SIGTERM if the launcher itself
dies (PR_SET_PDEATHSIG). Fast DDS shared-memory files left by killed nodes are removed at the end.
A node that exits while the graph runs is reported, restarted if ``respawn``, and takes the graph
down if ``required``.
"""

from __future__ import annotations

import ctypes
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

import yaml
from ament_index_python.packages import PackageNotFoundError, get_package_prefix, get_package_share_directory

SHM_DIR = pathlib.Path("/dev/shm")


class GraphError(ValueError):
    """The graph file or a node in it is not usable; str(error) says what to fix."""


@dataclass
class NodeSpec:
    name: str
    package: str
    executable: str
    arguments: list = field(default_factory=list)   # extra command-line arguments, before --ros-args
    parameters: dict = field(default_factory=dict)  # -p overrides on top of the parameter file
    respawn: bool = False
    respawn_delay: float = 1.0
    required: bool = False
    enabled: bool = True


def default_graph_file() -> pathlib.Path:
    return pathlib.Path(get_package_share_directory("hirobot_bringup"), "config", "graph.yaml")


def load_graph(path: str | os.PathLike | None = None) -> tuple[list[NodeSpec], pathlib.Path | None]:
    """Read a graph YAML file (see config/graph.yaml). Returns the node specs and the parameter file."""
    path = pathlib.Path(path) if path else default_graph_file()
    try:
        doc = yaml.safe_load(path.read_text())
    except FileNotFoundError:
        raise GraphError(f"graph file {path} does not exist") from None
    except yaml.YAMLError as exc:
        raise GraphError(f"graph file {path} is not valid YAML: {exc}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("nodes"), list):
        raise GraphError(f"graph file {path} needs a 'nodes:' list")
    specs = []
    known = set(NodeSpec.__dataclass_fields__)
    for i, entry in enumerate(doc["nodes"]):
        if not isinstance(entry, dict) or not {"name", "package", "executable"} <= set(entry):
            raise GraphError(f"{path}: node #{i + 1} needs name, package and executable")
        unknown = set(entry) - known
        if unknown:
            raise GraphError(f"{path}: node {entry['name']!r} has unknown key(s) {sorted(unknown)}")
        specs.append(NodeSpec(**entry))
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise GraphError(f"{path}: node names must be unique, got {names}")
    params = doc.get("parameters")
    params_file = (path.parent / params) if params else None
    if params_file is not None and not params_file.is_file():
        raise GraphError(f"{path}: parameter file {params_file} does not exist")
    return specs, params_file


def executable_path(package: str, executable: str) -> pathlib.Path:
    """Where ``ros2 run package executable`` finds the program: <prefix>/lib/<package>/<executable>."""
    try:
        prefix = get_package_prefix(package)
    except PackageNotFoundError:
        raise GraphError(f"package {package!r} not found: is the workspace built and sourced?") from None
    exe = pathlib.Path(prefix, "lib", package, executable)
    if not os.access(exe, os.X_OK):
        raise GraphError(f"package {package!r} has no executable {executable!r} (looked for {exe})")
    return exe


def param_arg(key: str, value) -> list[str]:
    """``-p key:=value`` with the value in the YAML form rcl parses (lists as [a, b])."""
    text = yaml.safe_dump(value, default_flow_style=True).strip()
    return ["-p", f"{key}:={text.removesuffix('...').strip()}"]


def node_command(spec: NodeSpec, params_file: pathlib.Path | None) -> list[str]:
    cmd = [str(executable_path(spec.package, spec.executable)), *map(str, spec.arguments),
           "--ros-args", "-r", f"__node:={spec.name}"]
    if params_file is not None:
        cmd += ["--params-file", str(params_file)]
    for key, value in spec.parameters.items():
        cmd += param_arg(key, value)
    return cmd


def _die_with_parent():
    """Run in the child before exec: get SIGTERM if the launcher dies, even by SIGKILL."""
    os.setsid()
    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def shm_files() -> set[str]:
    return {p.name for p in SHM_DIR.glob("*fastrtps*")} if SHM_DIR.is_dir() else set()


def _mapped_shm_names() -> set[str]:
    """Names of /dev/shm files some live process still maps (so they must not be removed)."""
    names = set()
    for maps in pathlib.Path("/proc").glob("[0-9]*/maps"):
        try:
            for line in maps.read_text().splitlines():
                if "/dev/shm/" in line:
                    names.add(line.rsplit("/dev/shm/", 1)[1].split()[0])
        except OSError:
            continue
    return names


def remove_stale_shm(before: set[str]) -> list[str]:
    """Remove Fast DDS shared-memory files that appeared since ``before`` and nothing maps any more."""
    in_use = _mapped_shm_names()
    removed = []
    for name in sorted(shm_files() - before):
        if name in in_use:
            continue
        try:
            (SHM_DIR / name).unlink()
            removed.append(name)
        except OSError:
            pass
    return removed


class _Child:
    def __init__(self, spec: NodeSpec, cmd: list[str]):
        self.spec = spec
        self.cmd = cmd
        self.proc: subprocess.Popen | None = None
        self.reader: threading.Thread | None = None
        self.restart_at: float | None = None
        self.finished = False  # exited, and that has been handled
        self.starts = 0


class Launcher:
    """Starts the nodes of a graph and supervises them until shutdown. ``run()`` returns an exit code:
    0 after Ctrl-C or when every node ended cleanly, 1 if a required node failed."""

    def __init__(self, specs: list[NodeSpec], params_file: pathlib.Path | None = None,
                 out=None, sigint_timeout: float = 5.0, sigterm_timeout: float = 3.0):
        self.out = out or sys.stdout
        self.sigint_timeout = sigint_timeout
        self.sigterm_timeout = sigterm_timeout
        self.children = [_Child(s, node_command(s, params_file)) for s in specs if s.enabled]
        if not self.children:
            raise GraphError("no enabled node in the graph")
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._status = 0
        self._shm_before = shm_files()
        self.env = dict(os.environ, PYTHONUNBUFFERED="1", RCUTILS_COLORIZED_OUTPUT="0",
                        RCUTILS_CONSOLE_OUTPUT_FORMAT="[{severity}] [{time}] {message}")
        try:
            self.env.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE",
                                str(pathlib.Path(get_package_share_directory("hirobot_bringup"), "config", "fastdds.xml")))
        except PackageNotFoundError:
            pass

    def log(self, name: str, line: str) -> None:
        with self._lock:
            self.out.write(f"[{name}] {line}\n")
            self.out.flush()

    def _pump(self, child: _Child, proc: subprocess.Popen) -> None:
        for raw in proc.stdout:
            self.log(child.spec.name, raw.decode(errors="replace").rstrip("\n"))

    def _start(self, child: _Child) -> None:
        child.proc = subprocess.Popen(child.cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, env=self.env, preexec_fn=_die_with_parent)
        child.starts += 1
        child.restart_at = None
        child.finished = False
        child.reader = threading.Thread(target=self._pump, args=(child, child.proc), daemon=True)
        child.reader.start()
        self.log("launcher", f"started {child.spec.name} (pid {child.proc.pid}): {' '.join(child.cmd)}")

    def request_stop(self, *_):
        self._stop.set()

    def run(self) -> int:
        old = {s: signal.signal(s, self.request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            for child in self.children:
                self._start(child)
            while not self._stop.is_set():
                if not self._supervise():
                    break
                self._stop.wait(0.1)
        finally:
            self.shutdown()
            for s, handler in old.items():
                signal.signal(s, handler)
        return self._status

    def _supervise(self) -> bool:
        """Handle exited and due-to-restart nodes. Returns False when the graph should end."""
        alive = False
        now = time.monotonic()
        for child in self.children:
            if child.restart_at is not None:
                alive = True
                if now >= child.restart_at:
                    self._start(child)
                continue
            if child.finished:
                continue
            code = child.proc.poll()
            if code is None:
                alive = True
                continue
            child.finished = True
            if child.reader is not None:
                child.reader.join(timeout=1.0)  # print its last words before the verdict
                child.reader = None
            how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
            self.log("launcher", f"{'ERROR: ' if code else ''}node {child.spec.name} {how}")
            if child.spec.required:
                self.log("launcher", f"{child.spec.name} is required: shutting the graph down")
                self._status = 1
                return False
            if child.spec.respawn:
                self.log("launcher", f"restarting {child.spec.name} in {child.spec.respawn_delay:g} s")
                child.restart_at = now + child.spec.respawn_delay
                alive = True
        return alive

    def _running(self) -> list[_Child]:
        return [c for c in self.children if c.proc is not None and c.proc.poll() is None]

    def _signal_all(self, sig: int) -> None:
        for child in self._running():
            try:
                os.killpg(child.proc.pid, sig)  # the whole group: a node's own helpers end too
            except ProcessLookupError:
                pass

    def shutdown(self) -> None:
        for child in self.children:
            child.restart_at = None
        for sig, timeout in ((signal.SIGINT, self.sigint_timeout), (signal.SIGTERM, self.sigterm_timeout),
                             (signal.SIGKILL, 2.0)):
            if not self._running():
                break
            if sig != signal.SIGINT:
                names = ", ".join(c.spec.name for c in self._running())
                self.log("launcher", f"{names} still running: sending {signal.Signals(sig).name}")
            self._signal_all(sig)
            deadline = time.monotonic() + timeout
            while self._running() and time.monotonic() < deadline:
                time.sleep(0.05)
        for child in self.children:
            if child.proc is not None:
                # leftover group members (a node's own children) go too
                try:
                    os.killpg(child.proc.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
                child.proc.wait()
            if child.reader is not None:
                child.reader.join(timeout=1.0)
        removed = remove_stale_shm(self._shm_before)
        if removed:
            self.log("launcher", f"removed {len(removed)} stale Fast DDS shared-memory file(s)")
        self.log("launcher", "all nodes stopped")
