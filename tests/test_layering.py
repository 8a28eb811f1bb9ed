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


def test_sim_device_uses_only_wire_and_config_from_drivers() -> None:
    allowed = ("drivers.wire", "drivers.config", "drivers.interfaces", "drivers.errors")
    bad = []
    for f in _files("sim_device"):
        for name in _imports(f):
            if (name == "drivers" or name.startswith("drivers.")) and not name.startswith(allowed):
                bad.append(f"{f.relative_to(ROOT)} imports {name}")
    assert not bad, "\n".join(bad)


def test_the_rule_catches_a_violation(tmp_path: Path) -> None:
    f = tmp_path / "x.py"
    f.write_text("import zmq\nfrom app.engine import Engine\n")
    assert {"zmq", "app.engine"} <= _imports(f)
