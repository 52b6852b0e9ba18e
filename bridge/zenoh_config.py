"""Zenoh sessions for the arm link: configuration on loopback, files, credentials.

The plant and the controller find each other with no multicast: peer mode,
multicast and gossip scouting off, one side *listens* on an explicit endpoint
(by default ``tcp/127.0.0.1:<7447 + instance>``) and the other *connects* to
it. Which side starts first does not matter: a connecting peer whose listener
is not up yet keeps retrying in the background. ``zenoh.open`` on the
connecting side then returns after Zenoh's 500 ms scouting delay; with the
listener up it usually returns within a few ms, but eclipse-zenoh 1.10.2
sometimes misses its own start condition and also waits the 500 ms (log:
"Scouting delay elapsed before start conditions are met").

Security (authentication, TLS, access control) comes from a Zenoh
configuration file, JSON5, given to :func:`open_session` (``config_file``);
``deploy/zenoh/`` ships one per role. The file is merged with the defaults
above (see :func:`build_config`): scouting stays off whatever it says, and its
relative file paths are read relative to the file's own folder.
"""

from __future__ import annotations

import json
import random
import socket
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import zenoh

DEFAULT_HOST = "127.0.0.1"
DEFAULT_BASE_PORT = 7447  # Zenoh's usual port; instance N listens on base + N
MODES = ("peer", "client", "router")

#: Keys of a Zenoh configuration that hold file paths (eclipse-zenoh 1.10): a
#: relative one in a configuration file is resolved against that file's folder.
PATH_KEYS: tuple[str, ...] = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/auth/pubkey/public_key_file",
    "transport/auth/pubkey/private_key_file",
    "transport/auth/pubkey/known_keys_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
)
# Never discover anyone: forced on every configuration, from a file or not.
_NO_SCOUTING = {"scouting/multicast/enabled": False, "scouting/gossip/enabled": False}


class LinkConfigError(ValueError):
    """An impossible link configuration (bad mode, endpoint, instance or capacity)."""


# -------------------------------------------------------------------- config


def default_endpoint(
    instance: int, *, host: str = DEFAULT_HOST, base_port: int = DEFAULT_BASE_PORT
) -> str:
    """The TCP endpoint of arm instance ``instance``: ``tcp/<host>:<base_port + instance>``."""
    if instance < 0 or not 0 < base_port + instance < 65536:
        raise LinkConfigError(f"no TCP port for instance {instance} with base {base_port}")
    return f"tcp/{host}:{base_port + instance}"


def config_dict(
    *, mode: str = "peer", listen: Sequence[str] = (), connect: Sequence[str] = ()
) -> dict:
    """The Zenoh configuration (as JSON-able dict) for explicit endpoints, no scouting.

    Parameters
    ----------
    mode : {"peer", "client", "router"}
        Zenoh node mode; the arm link uses ``"peer"``.
    listen, connect : sequence of str
        Zenoh locators such as ``"tcp/127.0.0.1:7447"``. Both are written even
        when empty: Zenoh's default for a peer is to listen on ``tcp/[::]:0``
        (every interface, a random port), which we do not want.

    Raises
    ------
    LinkConfigError
        On an unknown mode, a malformed endpoint, or a peer with neither
        listen nor connect endpoints (with scouting off it could find no one).
    """
    if mode not in MODES:
        raise LinkConfigError(f"mode must be one of {MODES}, got {mode!r}")
    for endpoint in (*listen, *connect):
        proto, sep, address = str(endpoint).partition("/")
        if not sep or not proto or ":" not in address:
            raise LinkConfigError(f"endpoint {endpoint!r} is not '<proto>/<host>:<port>'")
    if mode == "peer" and not listen and not connect:
        raise LinkConfigError("a peer with scouting off needs a listen or a connect endpoint")
    return {
        "mode": mode,
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        # No discovery of any kind: two processes meet only through the
        # endpoints above, so parallel instances (and CI jobs) never cross.
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }


def read_credentials(path: str | Path) -> tuple[str, str]:
    """The ``(user, password)`` of a credentials file: one line ``user:password``.

    The format is a line of Zenoh's ``usrpwd`` dictionary file, so the line the
    listening side holds for a user can be copied as is. The password goes
    through a file rather than a configuration or a command line so that it
    shows neither in a committed file nor in ``ps``.

    Raises
    ------
    LinkConfigError
        When the file cannot be read or is not one ``user:password`` line
        (the message never contains the password).
    """
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise LinkConfigError(f"cannot read credentials file {path}: {exc.strerror}") from exc
    lines = [line for line in lines if line.strip()]
    user, sep, password = lines[0].partition(":") if len(lines) == 1 else ("", "", "")
    if not (sep and user and password):
        raise LinkConfigError(f"credentials file {path} must hold one line 'user:password'")
    return user, password


def build_config(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    credentials_file: str | Path | None = None,
    overrides: Mapping[str, object] | None = None,
) -> zenoh.Config:
    """A :class:`zenoh.Config`: :func:`config_dict`, or a file merged with it.

    Without ``config_file`` this is exactly :func:`config_dict`. With one, the
    file (JSON5, any Zenoh 1.10 key) is the base and the defaults fill in
    what it leaves open:

    - ``mode``: the file's when it sets one, else the ``mode`` argument;
    - endpoints: a file that names listen or connect endpoints owns them (it
      describes a deployment, e.g. a client of a remote router) and the
      ``listen``/``connect`` arguments are ignored; a file that names none
      takes the arguments, checked as by :func:`config_dict`;
    - multicast and gossip scouting are switched off whatever the file says
      (access control is only as good as the control of who meets whom).

    Then, with or without a file, ``credentials_file`` sets
    ``transport/auth/usrpwd/user`` and ``password`` (:func:`read_credentials`),
    and ``overrides`` (Zenoh key path to JSON-able value, e.g.
    ``{"access_control/enabled": False}``) are written over the result, like
    zenohd's ``--cfg KEY:VALUE``. Finally every path under :data:`PATH_KEYS`
    is made absolute, a relative one against the file's folder (the working
    directory without a file), and must name an existing file.

    Parameters
    ----------
    mode : {"peer", "client", "router"}
        Zenoh node mode when the file sets none.
    listen, connect : sequence of str
        Zenoh locators such as ``"tcp/127.0.0.1:7447"``.
    config_file : str or Path, optional
        A Zenoh configuration file (JSON5).
    credentials_file : str or Path, optional
        One ``user:password`` line, for user/password authentication.
    overrides : mapping of str to object, optional
        Values written over everything else, by Zenoh key path.

    Raises
    ------
    LinkConfigError
        On an unknown mode, a malformed endpoint, a peer that could meet no
        one, an unreadable or invalid file, a missing file it refers to, bad
        credentials or an override Zenoh refuses.
    """
    if config_file is None:
        cfg = zenoh.Config.from_json5(
            json.dumps(config_dict(mode=mode, listen=listen, connect=connect))
        )
    else:
        cfg = _config_from_file(Path(config_file), mode=mode, listen=listen, connect=connect)
    if credentials_file is not None:
        user, password = read_credentials(credentials_file)
        _insert(cfg, "transport/auth/usrpwd/user", user)
        _insert(cfg, "transport/auth/usrpwd/password", password)
    for key, value in (overrides or {}).items():
        _insert(cfg, key, value)
    # Last, so that a path given in overrides is checked like the file's.
    _resolve_paths(cfg, Path(config_file).resolve().parent if config_file else Path.cwd())
    return cfg


def _config_from_file(
    path: Path, *, mode: str, listen: Sequence[str], connect: Sequence[str]
) -> zenoh.Config:
    """The file's configuration with the merge rules of :func:`build_config`."""
    if mode not in MODES:
        raise LinkConfigError(f"mode must be one of {MODES}, got {mode!r}")
    try:
        cfg = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise LinkConfigError(f"cannot load Zenoh configuration {path}: {exc}") from exc
    file_mode = json.loads(cfg.get_json("mode"))
    effective_mode = file_mode or mode
    # Zenoh fills unset keys with its defaults, so "the file names endpoints"
    # reads as "they differ from a default configuration's".
    default = zenoh.Config()
    names_endpoints = any(
        cfg.get_json(f"{section}/endpoints") != default.get_json(f"{section}/endpoints")
        for section in ("listen", "connect")
    )
    _insert(cfg, "mode", effective_mode)
    if not names_endpoints:
        d = config_dict(mode=effective_mode, listen=listen, connect=connect)
        _insert(cfg, "listen/endpoints", d["listen"]["endpoints"])
        _insert(cfg, "connect/endpoints", d["connect"]["endpoints"])
    for key, value in _NO_SCOUTING.items():
        _insert(cfg, key, value)
    return cfg


def _resolve_paths(cfg: zenoh.Config, folder: Path) -> None:
    """Make every :data:`PATH_KEYS` value absolute (relative to ``folder``) and check it."""
    for key in PATH_KEYS:
        value = json.loads(cfg.get_json(key))
        if value is None:
            continue
        resolved = folder / value  # an absolute value replaces the folder
        if not resolved.is_file():
            # Zenoh would only say so when the session opens, if at all.
            raise LinkConfigError(
                f"{key} names {resolved}, which is not a file "
                "(deploy/zenoh/make-secrets.sh writes the shipped configurations' secrets)"
            )
        _insert(cfg, key, str(resolved))


def _insert(cfg: zenoh.Config, key: str, value: object) -> None:
    """Write ``value`` (JSON-able) at Zenoh key path ``key``; LinkConfigError if refused."""
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        # The value stays out of the message: it may be a password.
        raise LinkConfigError(f"Zenoh refuses the value given for {key}: {exc}") from exc


def open_session(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: str | Path | None = None,
    credentials_file: str | Path | None = None,
    overrides: Mapping[str, object] | None = None,
) -> zenoh.Session:
    """Open a Zenoh session with :func:`build_config` (same parameters).

    A peer whose credentials or certificate the other side refuses still
    opens (it keeps retrying in the background) but meets no one; a client
    that cannot reach or is refused by its router raises.

    Raises
    ------
    LinkConfigError
        On a bad configuration.
    zenoh.ZError
        When a listen endpoint cannot be bound (e.g. the port is in use), or
        a client finds no router that accepts it.
    """
    return zenoh.open(
        build_config(
            mode=mode,
            listen=listen,
            connect=connect,
            config_file=config_file,
            credentials_file=credentials_file,
            overrides=overrides,
        )
    )


def free_local_port(host: str = DEFAULT_HOST) -> int:
    """A TCP port on ``host`` that was free a moment ago (for tests and benchmarks).

    Drawn below the kernel's ephemeral range (Linux: 32768-60999), so that an
    outgoing connection made between this check and the bind cannot take it.
    """
    rng = random.Random()
    for _ in range(200):
        port = rng.randrange(20000, 32000)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    raise OSError("no free TCP port in 20000-31999")


def wait_for_peers(session: zenoh.Session, *, count: int = 1, timeout_s: float = 5.0) -> bool:
    """Poll until ``session`` has ``count`` peers; False on timeout (never raises)."""
    deadline = time.monotonic() + timeout_s
    while len(session.info.peers_zid()) < count:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.005)
    return True
