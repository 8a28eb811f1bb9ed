"""Security across two network namespaces on this machine: CurveZMQ keys, allow-list, lease.

The test makes a network namespace and a veth pair itself (``ip netns`` + ``ip link``), runs
``stagelab sim`` inside the namespace bound to its veth address with keys from
``stagelab keys``, and connects from the root namespace:

- with the right keys (client key on the allow-list) the app's DAQ client works end to end;
- without keys, and with a key pair that is not on the allow-list, nothing is answered;
- a second client with valid keys cannot take control while the first holds the lease (it may
  watch), and its commands are refused with ``not_controller``;
- the raw-TCP serial endpoints (which cannot do CURVE) stay on the namespace's loopback.

Skipped, with the reason, where the process lacks the rights (not root, no ``ip``, or
``ip netns add`` refused). Everything made is removed in a finalizer, also on failure.
A last test, which needs no namespace, checks that binding a non-loopback address without keys
refuses to start and says why.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers import wire
from drivers.config import EndpointsConfig, RigConfig
from drivers.daq_twin import CurveClientKeys, TwinDaq, TwinLink
from drivers.errors import DeviceTimeout, NotController
from drivers.interfaces import AcquisitionConfig

REPO = Path(__file__).resolve().parents[2]
STAGELAB = [sys.executable, "-m", "app.cli.main"]
PORT_BASE = 6100


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=20)


@dataclass
class Netns:
    name: str
    host_if: str
    ns_if: str
    host_addr: str
    ns_addr: str


@pytest.fixture
def netns() -> Iterator[Netns]:
    if shutil.which("ip") is None:
        pytest.skip("the `ip` command (iproute2) is not installed")
    if os.geteuid() != 0:
        pytest.skip("creating network namespaces needs root (CAP_SYS_ADMIN, CAP_NET_ADMIN)")
    tag = os.getpid() % 10000
    ns = Netns(f"stl-rig-{tag}", f"stlh{tag}", f"stlr{tag}", f"10.213.{tag % 250}.1",
               f"10.213.{tag % 250}.2")
    made = _ip("netns", "add", ns.name, check=False)
    if made.returncode != 0:
        pytest.skip(f"`ip netns add` refused: {made.stderr.strip()}")
    try:
        for cmd in (["link", "add", ns.host_if, "type", "veth", "peer", "name", ns.ns_if],
                    ["link", "set", ns.ns_if, "netns", ns.name],
                    ["addr", "add", f"{ns.host_addr}/30", "dev", ns.host_if],
                    ["link", "set", ns.host_if, "up"],
                    ["netns", "exec", ns.name, "ip", "addr", "add", f"{ns.ns_addr}/30", "dev",
                     ns.ns_if],
                    ["netns", "exec", ns.name, "ip", "link", "set", ns.ns_if, "up"],
                    ["netns", "exec", ns.name, "ip", "link", "set", "lo", "up"]):
            r = _ip(*cmd, check=False)
            if r.returncode != 0:
                pytest.skip(f"`ip {' '.join(cmd)}` refused: {r.stderr.strip()}")
        yield ns
    finally:
        _ip("netns", "del", ns.name, check=False)  # also removes the veth pair
        if _ip("link", "show", ns.host_if, check=False).returncode == 0:
            _ip("link", "del", ns.host_if, check=False)
        assert ns.name not in _ip("netns", "list").stdout


def _make_keys(keys: Path) -> None:
    r = subprocess.run([*STAGELAB, "keys", "--out", str(keys), "--name", "server", "--name",
                        "client", "--name", "intruder", "--json"], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    made = {k["name"] for k in json.loads(r.stdout)["keys"]}
    assert made == {"server", "client", "intruder"}
    assert (keys / "server.key_secret").stat().st_mode & 0o077 == 0  # secret not world-readable


def _rig_overrides(host: str, keys: Path | None) -> list[str]:
    sets = [f'endpoints.host="{host}"', 'sim.plant="linear"', 'sim.pace="fast"']
    if keys is not None:
        sets += [f'security.keys_dir="{keys}"', 'security.allowed_clients=["client"]']
    out = []
    for s in sets:
        out += ["--set", s]
    return out


def _start_sim(ns: Netns, keys: Path) -> tuple[subprocess.Popen[str], dict[str, Any]]:
    proc = subprocess.Popen(
        ["ip", "netns", "exec", ns.name, *STAGELAB, "sim", "--json", "--port-base",
         str(PORT_BASE), *_rig_overrides(ns.ns_addr, keys)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    ready, _, _ = select.select([proc.stdout], [], [], 60.0)
    if not ready:
        proc.kill()
        raise AssertionError(f"stagelab sim did not start within 60 s: {proc.communicate()}")
    line = proc.stdout.readline()
    if not line:
        raise AssertionError(f"stagelab sim exited: {proc.communicate()}")
    return proc, json.loads(line)


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


def _endpoints(ns: Netns) -> EndpointsConfig:
    return EndpointsConfig(host=ns.ns_addr).with_port_base(PORT_BASE)


def _asks_status(ep: EndpointsConfig, curve: CurveClientKeys | None, timeout_s: float) -> dict[str, Any]:
    link = TwinLink("probe", f"tcp://{ep.host}:{ep.daq_port}", timeout_s=timeout_s, curve=curve)
    try:
        link.open(want_control=False)
        return link.request(wire.DaqStatus(id=0))
    finally:
        link.close(release=False)


@pytest.mark.netns
@pytest.mark.timeout(120)
def test_curve_keys_allow_list_and_lease_across_namespaces(netns: Netns, tmp_path: Path) -> None:
    keys = tmp_path / "keys"
    _make_keys(keys)
    proc, ready = _start_sim(netns, keys)
    try:
        assert ready["endpoints"]["daq"] == f"tcp://{netns.ns_addr}:{PORT_BASE}"
        ep = _endpoints(netns)
        good = CurveClientKeys.from_files(keys, "server", "client")
        intruder = CurveClientKeys.from_files(keys, "server", "intruder")
        cfg = RigConfig()
        # 1. the right keys: the app's DAQ client does a whole waveform across the veth
        daq = TwinDaq(ep, cfg, curve=good, timeout_s=10.0)
        daq.connect()
        try:
            daq.configure(AcquisitionConfig(10_000.0, ("ao0",), ("ai_sensor", "ai_monitor"), 500))
            daq.load_waveform(np.linspace(0.0, 1.0, 3000))
            daq.start()
            got = 0
            while (blk := daq.read_block(timeout_s=10.0)) is not None:
                got += blk.n_samples
            assert got == 3000 and daq.lost_samples == 0
            # 2. no keys, and keys not on the allow-list: no answer at all
            with pytest.raises(DeviceTimeout):
                _asks_status(ep, None, timeout_s=1.5)
            with pytest.raises(DeviceTimeout):
                _asks_status(ep, intruder, timeout_s=1.5)
            # 3. a second client with valid keys may watch but not take control
            assert _asks_status(ep, good, timeout_s=5.0)["running"] is False
            second = TwinDaq(ep, cfg, curve=good, timeout_s=5.0)
            with pytest.raises(NotController):
                second.connect()
            link = TwinLink("second", f"tcp://{ep.host}:{ep.daq_port}", curve=good, timeout_s=5.0)
            link.open(want_control=True)
            try:
                assert link.controller is False
                with pytest.raises(NotController):
                    link.request(wire.DaqStop(id=0))
                with pytest.raises(NotController):
                    link.request(wire.DaqWriteAo(id=0, channel="ao0", voltage_v=1.0))
            finally:
                link.close(release=False)
        finally:
            daq.close()
        # 4. the serial endpoints (raw TCP, no CURVE) are not reachable from outside
        import socket

        for port in (ep.amplifier_port, ep.torque_port):
            with pytest.raises(OSError):
                socket.create_connection((netns.ns_addr, port), timeout=2.0).close()
        assert proc.poll() is None, "the rig died during the test"
    finally:
        _stop(proc)


@pytest.mark.netns
@pytest.mark.timeout(60)
def test_non_loopback_without_keys_refuses_in_the_namespace(netns: Netns) -> None:
    r = subprocess.run(["ip", "netns", "exec", netns.name, *STAGELAB, "sim", "--port-base",
                        str(PORT_BASE), *_rig_overrides(netns.ns_addr, None)],
                       cwd=REPO, capture_output=True, text=True, timeout=50)
    assert r.returncode != 0
    assert netns.ns_addr in r.stderr and "loopback" in r.stderr and "CurveZMQ" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.timeout(60)
@pytest.mark.parametrize("host", ["0.0.0.0", "192.0.2.10"])
def test_non_loopback_without_keys_refuses_to_start_and_says_why(host: str) -> None:
    """No namespace needed: the refusal comes before any socket is bound."""
    r = subprocess.run([*STAGELAB, "sim", *_rig_overrides(host, None)], cwd=REPO,
                       capture_output=True, text=True, timeout=50)
    assert r.returncode != 0
    for words in (host, "loopback", "CurveZMQ", "security.keys_dir"):
        assert words in r.stderr, (words, r.stderr)
    assert "Traceback" not in r.stderr
