"""Across two network namespaces (ip netns + a veth pair, made and removed here): the rig binds a
non-loopback address with CurveZMQ; a client with an allowed key reaches it, one without keys or
with an unlisted key is refused, and a second client cannot take control. Skipped, with the
reason, where this machine does not allow creating namespaces."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest
import zmq.auth

pytestmark = pytest.mark.netns

TAG = f"{os.getpid() % 100000}"
RIG_NS, CLI_NS = f"slr{TAG}", f"slc{TAG}"
RIG_IP, CLI_IP = "10.231.77.1", "10.231.77.2"


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@pytest.fixture
def namespaces() -> Iterator[None]:
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command: cannot create network namespaces")
    probe = subprocess.run(["ip", "netns", "add", RIG_NS], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot create network namespaces here: {probe.stderr.strip()}")
    try:
        _ip("netns", "add", CLI_NS)
        _ip("link", "add", f"vr{TAG}", "type", "veth", "peer", "name", f"vc{TAG}")
        _ip("link", "set", f"vr{TAG}", "netns", RIG_NS)
        _ip("link", "set", f"vc{TAG}", "netns", CLI_NS)
        for ns, dev, addr in ((RIG_NS, f"vr{TAG}", RIG_IP), (CLI_NS, f"vc{TAG}", CLI_IP)):
            _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        yield
    finally:
        for ns in (RIG_NS, CLI_NS):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


CLIENT = textwrap.dedent("""
    import json, sys
    from drivers.config import load_rig_config
    from drivers.daq_twin import CurveClientKeys, TwinDaq
    from drivers.errors import DeviceError
    cfg = load_rig_config(sys.argv[1])
    keys_dir, name = sys.argv[2], sys.argv[3]
    curve = None if name == "none" else CurveClientKeys.from_files(keys_dir, client=name)
    out = {}
    first = TwinDaq(cfg.endpoints, cfg, curve=curve, timeout_s=1.5)
    try:
        first.connect()
        first.write_ao_v("ao0", 1.25)
        out["ok"] = True
        out["ao_v"] = first.status().ao_v["ao0"]
        second = TwinDaq(cfg.endpoints, cfg, curve=curve, timeout_s=1.5)
        try:
            second.connect()
            out["second"] = "controller"
        except DeviceError as exc:
            out["second"] = exc.code
        second.abandon()
        first.close()
    except DeviceError as exc:
        out["ok"] = False
        out["error"] = exc.code
        first.abandon()
    print(json.dumps(out))
""")


def test_curve_across_namespaces(namespaces: None, tmp_path: Path, repo_root: Path) -> None:
    keys = tmp_path / "keys"
    keys.mkdir()
    for name in ("server", "client", "intruder"):
        zmq.auth.create_certificates(str(keys), name)
    rig_toml = tmp_path / "rig.toml"
    rig_toml.write_text(textwrap.dedent(f"""
        [endpoints]
        host = "{RIG_IP}"
        [sim]
        plant = "linear"
        pace = "fast"
        [security]
        keys_dir = "{keys}"
        allowed_clients = ["client"]
    """))
    sim = subprocess.Popen(["ip", "netns", "exec", RIG_NS, sys.executable, "-m", "app.cli.main",
                            "sim", "--rig", str(rig_toml), "--json"], cwd=repo_root,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert sim.stdout is not None
        line = sim.stdout.readline()
        assert line, sim.stderr.read() if sim.stderr else "no output"
        assert json.loads(line)["endpoints"]["daq"] == f"tcp://{RIG_IP}:5550"

        def client(name: str) -> dict[str, object]:
            r = subprocess.run(["ip", "netns", "exec", CLI_NS, sys.executable, "-c", CLIENT,
                                str(rig_toml), str(keys), name], cwd=repo_root,
                               capture_output=True, text=True, timeout=60)
            assert r.returncode == 0, r.stderr
            return json.loads(r.stdout)

        allowed = client("client")
        assert allowed["ok"] is True and abs(float(allowed["ao_v"]) - 1.25) < 0.002  # type: ignore[arg-type]
        assert allowed["second"] == "not_controller"
        for name in ("none", "intruder"):
            refused = client(name)
            assert refused == {"ok": False, "error": "timeout"}
    finally:
        sim.send_signal(signal.SIGINT)
        try:
            sim.wait(timeout=10)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait(5)
