"""Server side of the wire protocol's security, shared by every server that speaks it.

Loopback by default; binding any other address needs CurveZMQ: the server's key pair and an
allow-list of client public keys from the rig config's [security] section (keys made by
`stagelab keys`). Without them the server refuses to start and says why. Used by the simulated
rig (sim_device/server.py) and the myRIO service (drivers/myrio/service.py).
"""

from __future__ import annotations

from typing import Any

import zmq
import zmq.utils.z85
from zmq.auth.thread import ThreadAuthenticator

from drivers.config import ConfigError, RigConfig, host_is_loopback, load_curve_keys

#: ZAP domain of every CURVE socket of a stagelab server.
ZAP_DOMAIN = "stagelab"


def z85_key(key: bytes) -> bytes:
    """A CURVE public key in its z85 text form (40 bytes), whether given raw (32) or z85."""
    return zmq.utils.z85.encode(key) if len(key) == 32 else key


class AllowList:
    """CURVE credentials provider for ThreadAuthenticator: accept only the listed public keys."""

    def __init__(self, allowed: set[bytes]) -> None:
        self.allowed = {z85_key(k) for k in allowed}

    def callback(self, domain: str, key: bytes) -> bool:
        return z85_key(key) in self.allowed


class CurveServer:
    """The security of one server: refuse a non-loopback host without keys, else run CURVE.

    Create it before binding (it raises ConfigError naming the field when the host is not
    loopback and no keys are configured), call secure(socket) on every socket before bind, and
    stop() at shutdown.
    """

    def __init__(self, ctx: zmq.Context[Any], config: RigConfig) -> None:
        host = config.endpoints.host
        self.keys = load_curve_keys(config)
        if not host_is_loopback(host) and self.keys is None:
            raise ConfigError(f"endpoints.host: Value of {host!r} is not a loopback address, and "
                              "binding beyond loopback needs CurveZMQ: set security.keys_dir "
                              "(keys from `stagelab keys`) and security.allowed_clients")
        self._auth: ThreadAuthenticator | None = None
        if self.keys is not None:
            self._auth = ThreadAuthenticator(ctx)
            self._auth.start()
            self._auth.configure_curve_callback(domain=ZAP_DOMAIN,
                                                credentials_provider=AllowList(self.keys[2]))

    @property
    def enabled(self) -> bool:
        return self.keys is not None

    def secure(self, socket: zmq.Socket[Any]) -> None:
        """Make socket a CURVE server on the allow-list (no-op on loopback without keys)."""
        if self.keys is None:
            return
        socket.curve_publickey = self.keys[0]
        socket.curve_secretkey = self.keys[1]
        socket.curve_server = True
        socket.zap_domain = ZAP_DOMAIN.encode()

    def stop(self) -> None:
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
