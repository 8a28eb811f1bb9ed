"""`stagelab devices`: each configured device, its backend, its address and whether it answers."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

from app.cli.common import fail, print_json
from drivers.config import ConfigError, EndpointsConfig, RigConfig, load_rig_config
from drivers.errors import DeviceError

#: Bound on each probe's wait, s.
PROBE_TIMEOUT_S = 1.0


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("devices", help="list the configured devices and probe each one")
    p.add_argument("--rig", default=None, help="rig config file (default configs/rig.toml)")
    p.add_argument("--sim", action="store_true",
                   help="start an embedded simulated rig first and probe its twins")
    p.add_argument("--port-base", type=int, default=None,
                   help="the rig's endpoints are on consecutive ports from N (as `stagelab sim`)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override a rig config value (repeatable)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def port_base_overrides(port_base: int) -> list[str]:
    """--set overrides putting every endpoint on consecutive ports from port_base."""
    names = [k for k in EndpointsConfig.model_fields if k.endswith("_port")]
    return [f"endpoints.{k}={port_base + i}" for i, k in enumerate(names)]


def _probe(fn: Callable[[], str]) -> tuple[bool, str]:
    try:
        return True, fn()
    except DeviceError as exc:
        return False, str(exc)
    except (OSError, ValueError) as exc:
        return False, f"{type(exc).__name__}: {exc}"


def probe_devices(cfg: RigConfig, ep: EndpointsConfig) -> list[dict[str, Any]]:
    """Probe every configured device; never raises for a device that does not answer."""
    from drivers.amplifier import SerialAmplifier
    from drivers.daq_twin import CurveClientKeys, TwinLink
    from drivers.sensor_twin import TwinSensor
    from drivers.sim_control import SimControl
    from drivers.torque import SerialTorqueTool
    from drivers.wire import DaqStatus

    curve = CurveClientKeys.from_config(cfg)
    h = ep.host
    out: list[dict[str, Any]] = []

    def add(name: str, kind: str, backend: str, address: str, fn: Callable[[], str]) -> None:
        ok, detail = _probe(fn)
        out.append({"name": name, "kind": kind, "backend": backend, "address": address,
                    "ok": ok, "detail": detail})

    be = cfg.backends
    if be.daq == "twin":
        addr = f"tcp://{h}:{ep.daq_port}"

        def daq() -> str:
            link = TwinLink("daq", addr, timeout_s=PROBE_TIMEOUT_S, curve=curve)
            try:
                hello = link.open(want_control=False)
                st = link.request(DaqStatus(id=0))
            finally:
                link.close()
            return (f"pace {hello['pace']}, {hello['sample_rate_hz']:g} Hz, "
                    f"{'running' if st['running'] else 'idle'}")

        add("daq", "daq", "twin", addr, daq)
    else:
        myrio = cfg.myrio_config()

        def fpga() -> str:
            from drivers.myrio.fpga import FpgaDaq

            d = FpgaDaq(myrio, cfg.daq, hal=cfg.hal)
            d.connect()
            d.close()
            return "session opened"

        add("daq", "daq", "myrio", str(myrio.resource), fpga)

    amp_url = f"socket://{h}:{ep.amplifier_port}" if be.amplifier == "twin" else cfg.amplifier.url

    def amplifier() -> str:
        amp = SerialAmplifier(cfg.amplifier.model_copy(update={"url": amp_url, "retries": 0,
                                                               "timeout_s": PROBE_TIMEOUT_S}))
        amp.connect()
        try:
            st = amp.state()
        finally:
            amp.close()
        return (f"{amp.identity}; {'enabled' if st.enabled else 'disabled'}"
                f"{', TRIPPED' if st.tripped else ''}")

    add("amplifier", "amplifier", be.amplifier, amp_url, amplifier)

    sensor_addr = f"tcp://{h}:{ep.sensor_port}"

    def sensor() -> str:
        with TwinSensor(ep, cfg, timeout_s=PROBE_TIMEOUT_S, curve=curve) as s:
            st = s.state()
        return (f"{st.sensitivity_um_per_v:g} µm/V, {'connected' if st.connected else 'UNPLUGGED'}"
                f"{', over range' if st.over_range else ''}")

    add("sensor", "sensor", be.sensor, sensor_addr, sensor)

    torque_url = f"socket://{h}:{ep.torque_port}" if be.torque == "twin" else cfg.torque.url

    def torque() -> str:
        tool = SerialTorqueTool(cfg.torque.model_copy(update={"url": torque_url, "retries": 0,
                                                              "timeout_s": PROBE_TIMEOUT_S}))
        tool.connect()
        try:
            r = tool.read_torque()
        finally:
            tool.close()
        return f"reads {r.torque_nm * 1e3:.3f} mN·m ({r.raw.strip()!r})"

    add("torque", "torque_tool", be.torque, torque_url, torque)

    if "twin" in (be.daq, be.amplifier, be.sensor, be.torque):
        ctl_addr = f"tcp://{h}:{ep.sim_control_port}"

        def control() -> str:
            with SimControl(ep, timeout_s=PROBE_TIMEOUT_S, curve=curve) as sim:
                st = sim.state()
            return f"Δy {st['offset_mm']:g} mm, preload {st['preload_n']:g} N"

        add("sim_control", "sim_control", "twin", ctl_addr, control)
    return out


def run(args: argparse.Namespace) -> int:
    overrides = list(args.set)
    if args.port_base is not None:
        overrides += port_base_overrides(args.port_base)
    try:
        cfg = load_rig_config(args.rig, overrides)
    except ConfigError as exc:
        return fail(str(exc))
    rig = None
    if args.sim:
        from sim_device.server import start_embedded

        try:
            rig = start_embedded(cfg, cfg.sim.pace)
        except ConfigError as exc:
            return fail(str(exc))
        ep = rig.endpoints
    else:
        ep = cfg.endpoints
    try:
        devices = probe_devices(cfg, ep)
    except (ConfigError, ValueError, OSError) as exc:
        return fail(str(exc))
    finally:
        if rig is not None:
            rig.stop()
    if args.json:
        print_json({"devices": devices})
    else:
        for d in devices:
            mark = "ok " if d["ok"] else "-- "
            print(f"{mark}{d['name']:12s} {d['backend']:7s} {d['address']:28s} {d['detail']}")
    return 0 if all(d["ok"] for d in devices) else 1
