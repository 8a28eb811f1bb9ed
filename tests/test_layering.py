"""Dependencies point down: app -> drivers; sim_device shares only wire/config with drivers;
sim_device/model is pure physics (no sockets, clocks, files or serial)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module in {"drivers", "sim_device", "app"}:
                # `from drivers import wire` imports the sub-module drivers.wire
                names.update(f"{node.module}.{a.name}" for a in node.names)
            else:
                names.add(node.module)
    return names


def _files(pkg: str) -> list[Path]:
    return sorted((ROOT / pkg).rglob("*.py"))


RULES = [
    # (package, forbidden top-level import prefixes)
    ("drivers", ("app", "sim_device")),
    ("sim_device", ("app",)),
    ("sim_device/model", ("zmq", "serial", "h5py", "socket", "time", "datetime", "threading",
                          "asyncio", "textual", "drivers", "sim_device.server",
                          "sim_device.twins", "sim_device.rig")),
]


@pytest.mark.parametrize("pkg,forbidden", RULES)
def test_layer_imports(pkg: str, forbidden: tuple[str, ...]) -> None:
    bad = []
    for f in _files(pkg):
        for name in _imports(f):
            if any(name == p or name.startswith(p + ".") for p in forbidden):
                bad.append(f"{f.relative_to(ROOT)} imports {name}")
    assert not bad, "layering violated:\n" + "\n".join(bad)


def _drivers_imports(path: Path) -> list[tuple[str, str]]:
    """(module, name) for every `from drivers.X import name` / `import drivers.X` in a file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    out: list[tuple[str, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, "*") for a in node.names if a.name.split(".")[0] == "drivers"]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "drivers":
                out += [(f"drivers.{a.name}", "*") for a in node.names]
            elif node.module.startswith("drivers."):
                out += [(node.module, a.name) for a in node.names]
    return out


#: What sim_device may take from drivers: the shared wire messages and their server-side security,
#: the rig configuration, the
#: typed errors and interface dataclasses -- and, from the device modules, only config models.
SHARED_MODULES = ("drivers.wire", "drivers.security", "drivers.config", "drivers.interfaces",
                  "drivers.errors", "drivers.myrio.config")
CONFIG_ONLY_MODULES = ("drivers.amplifier", "drivers.torque", "drivers.sensor", "drivers.preload")


def _allowed(module: str, name: str) -> bool:
    if module in SHARED_MODULES:
        return True
    return module in CONFIG_ONLY_MODULES and name.endswith("Config")


def test_sim_device_uses_only_wire_and_config_from_drivers() -> None:
    bad = [
        f"{f.relative_to(ROOT)} imports {name} from {module}"
        for f in _files("sim_device")
        for module, name in _drivers_imports(f)
        if not _allowed(module, name)
    ]
    assert not bad, "\n".join(bad)


def test_the_sim_device_rule_catches_a_driver_class(tmp_path: Path) -> None:
    f = tmp_path / "x.py"
    f.write_text("from drivers.amplifier import SerialAmplifier, AmplifierConfig\n")
    found = _drivers_imports(f)
    assert [_allowed(m, n) for m, n in found] == [False, True]


def test_the_rule_catches_a_violation(tmp_path: Path) -> None:
    f = tmp_path / "x.py"
    f.write_text("import zmq\nfrom app.engine import Engine\n")
    assert {"zmq", "app.engine"} <= _imports(f)
