"""Where a Rerun recording goes: the ``--rerun`` sink spec, parsed once, opened once.

Grammar (one string, as given to ``--rerun``)::

    save=PATH.rrd                 write a file (the default when headless)
    spawn                         start the native viewer and stream to it (needs a display)
    connect[=URL]                 stream to a running viewer / server
                                  (default rerun+http://127.0.0.1:9876/proxy)
    web[=WEB_PORT[:GRPC_PORT]]    serve the web viewer on localhost and print its address
                                  (defaults 9090 and 9876)

Parsing is pure and raises `RerunSinkError` (a `ValueError`) at configuration
time, so a bad option fails before the plant starts rather than mid-flight
(STYLE.md 9). `open_stream` is the only function here that touches a socket or
a file.

Several processes, one recording. Rerun merges everything that carries the
same ``recording_id``; what differs per sink is who may open it:

* ``save``: one file per process while the run goes (`SinkSpec.for_process`
  appends the role, ``run.rrd`` -> ``run.plant.rrd``: two writers cannot share
  a file); after the run the launcher merges them into the one file asked for
  with Rerun's own tool (`merge_recordings`, ``rerun rrd merge``).
* ``spawn`` / ``web``: one process (the launcher) opens the viewer or the server;
  the others get ``connect=URL`` of it (`SinkSpec.for_process` does that too).
* ``connect``: every process connects to the same URL.
"""

from __future__ import annotations

import os
import subprocess
import sys
import urllib.parse
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import rerun as rr

APPLICATION_ID = "amsitl"
DEFAULT_CONNECT_URL = "rerun+http://127.0.0.1:9876/proxy"
DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876
_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
SinkKind = Literal["save", "spawn", "connect", "web"]


class RerunSinkError(ValueError):
    """A ``--rerun`` sink spec that cannot be parsed or cannot be opened here."""


@dataclass(frozen=True)
class SinkSpec:
    """A parsed sink.

    Attributes
    ----------
    kind : ``"save"``, ``"spawn"``, ``"connect"`` or ``"web"``.
    path : the ``.rrd`` file (``save`` only).
    url : the gRPC URL to stream to (``connect`` only).
    web_port, grpc_port : TCP ports on 127.0.0.1 (``web`` only).
    """

    kind: SinkKind
    path: Path | None = None
    url: str | None = None
    web_port: int = DEFAULT_WEB_PORT
    grpc_port: int = DEFAULT_GRPC_PORT

    def __str__(self) -> str:
        if self.kind == "save":
            return f"save={self.path}"
        if self.kind == "connect":
            return f"connect={self.url}"
        if self.kind == "web":
            return f"web={self.web_port}:{self.grpc_port}"
        return self.kind

    def for_process(self, role: str) -> SinkSpec:
        """The sink a child process (``role``: ``"plant"``, ``"controller"``) should open.

        ``save`` gets a file of its own (two writers cannot share one file);
        ``spawn`` and ``web`` become ``connect`` to the viewer / server the
        launcher opened with this spec; ``connect`` is unchanged.
        """
        if not role or not role.replace("_", "").isalnum():
            raise RerunSinkError(f"process role must be a plain word, got {role!r}")
        if self.kind == "save":
            assert self.path is not None
            return replace(self, path=self.path.with_suffix(f".{role}.rrd"))
        if self.kind == "spawn":
            return SinkSpec("connect", url=DEFAULT_CONNECT_URL)
        if self.kind == "web":
            return SinkSpec("connect", url=f"rerun+http://127.0.0.1:{self.grpc_port}/proxy")
        return self


def _port(text: str, what: str, spec: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise RerunSinkError(f"--rerun {spec!r}: {what} must be a number, got {text!r}") from None
    if not 1 <= port <= 65535:
        raise RerunSinkError(f"--rerun {spec!r}: {what} must be in 1..65535, got {port}")
    return port


def parse_sink(spec: str) -> SinkSpec:
    """Parse a ``--rerun`` value (see the module docstring for the grammar).

    Raises
    ------
    RerunSinkError
        On an unknown kind, a missing or extra value, a path that is not a
        ``.rrd`` file, a URL with a scheme Rerun does not accept, or a bad port.
    """
    text = spec.strip()
    kind, sep, value = text.partition("=")
    kind = kind.strip().lower()
    value = value.strip()
    forms = "save=PATH.rrd, spawn, connect[=URL], web[=WEB_PORT[:GRPC_PORT]]"
    if kind == "save":
        if not value:
            raise RerunSinkError(f"--rerun {spec!r}: save needs a file, e.g. save=run.rrd")
        path = Path(value).expanduser()
        if path.suffix != ".rrd" or not path.stem:
            raise RerunSinkError(f"--rerun {spec!r}: the file must end in .rrd, got {value!r}")
        return SinkSpec("save", path=path)
    if kind == "spawn":
        if sep:
            raise RerunSinkError(f"--rerun {spec!r}: spawn takes no value")
        return SinkSpec("spawn")
    if kind == "connect":
        url = value or DEFAULT_CONNECT_URL
        if sep and not value:
            raise RerunSinkError(f"--rerun {spec!r}: connect= needs a URL ({DEFAULT_CONNECT_URL})")
        if not url.startswith(_URL_SCHEMES) or len(url) <= len(url.split("//")[0]) + 2:
            raise RerunSinkError(
                f"--rerun {spec!r}: the URL must start with one of {', '.join(_URL_SCHEMES)}"
                f" and name a host, e.g. {DEFAULT_CONNECT_URL}"
            )
        return SinkSpec("connect", url=url)
    if kind == "web":
        if sep and not value:
            raise RerunSinkError(f"--rerun {spec!r}: web= needs WEB_PORT[:GRPC_PORT]")
        if not value:
            return SinkSpec("web")
        web_text, colon, grpc_text = value.partition(":")
        web_port = _port(web_text, "the web port", spec)
        grpc_port = _port(grpc_text, "the gRPC port", spec) if colon else DEFAULT_GRPC_PORT
        if web_port == grpc_port:
            raise RerunSinkError(f"--rerun {spec!r}: web and gRPC ports must differ")
        return SinkSpec("web", web_port=web_port, grpc_port=grpc_port)
    raise RerunSinkError(f"--rerun {spec!r}: unknown sink {kind!r}; expected one of {forms}")


def has_display() -> bool:
    """True if a native viewer could open a window (X11 or Wayland)."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def default_sink(path: str | Path) -> SinkSpec:
    """``save=path`` when headless, ``spawn`` when a display exists (issue 6)."""
    return SinkSpec("spawn") if has_display() else parse_sink(f"save={path}")


def web_viewer_address(spec: SinkSpec) -> str:
    """The address to open in a browser for a ``web`` sink (viewer + its data URL)."""
    grpc_url = f"rerun+http://127.0.0.1:{spec.grpc_port}/proxy"
    return f"http://127.0.0.1:{spec.web_port}/?url={urllib.parse.quote(grpc_url, safe='')}"


def open_stream(
    spec: SinkSpec,
    *,
    recording_id: str,
    blueprint: object | None = None,
    recording_name: str | None = None,
) -> tuple[rr.RecordingStream, str | None]:
    """Create the recording stream for ``spec`` and attach its sink.

    Parameters
    ----------
    spec : the parsed sink.
    recording_id : shared by every process of one run, so Rerun merges them.
    blueprint : a ``rerun.blueprint.Blueprint`` sent as the default layout.
    recording_name : shown in the viewer's recording list.

    Returns
    -------
    The stream (its own, not Rerun's global one: several recorders may live in
    one process, e.g. in tests) and, for ``web``, the address to open.

    Raises
    ------
    RerunSinkError
        ``spawn`` without a display, a ``save`` directory that cannot be created,
        or a port that cannot be bound.
    """
    rec = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=recording_id)
    address = None
    try:
        if spec.kind == "save":
            assert spec.path is not None
            spec.path.parent.mkdir(parents=True, exist_ok=True)
            rec.save(spec.path, default_blueprint=blueprint)
        elif spec.kind == "spawn":
            if not has_display():
                raise RerunSinkError(
                    "--rerun spawn needs a display (DISPLAY/WAYLAND_DISPLAY unset); "
                    "use save=PATH.rrd or web"
                )
            rec.spawn(default_blueprint=blueprint)
        elif spec.kind == "connect":
            rec.connect_grpc(spec.url, default_blueprint=blueprint)
        else:
            url = rec.serve_grpc(grpc_port=spec.grpc_port, default_blueprint=blueprint)
            rr.serve_web_viewer(web_port=spec.web_port, open_browser=False, connect_to=url)
            address = web_viewer_address(spec)
    except (OSError, RuntimeError) as exc:
        raise RerunSinkError(f"--rerun {spec}: cannot open the sink: {exc}") from exc
    if recording_name:
        rec.send_recording_name(recording_name)
    return rec, address


def merge_recordings(parts: Sequence[Path], out: Path, *, timeout_s: float = 300.0) -> None:
    """Merge ``.rrd`` files into ``out`` with Rerun's own tool (``rerun rrd merge``).

    The parts of one run carry the same recording id, so ``out`` holds one
    recording (and their blueprints). Written to a temporary name and renamed,
    so ``out`` is never a half-written file. A part cut short by a killed writer
    (no footer) is merged up to its last complete message.

    Raises
    ------
    RerunSinkError
        If a part is missing, the tool fails or takes longer than ``timeout_s`` [s],
        or the result holds no recording (the tool skips unreadable input); the
        parts are kept.
    """
    from rerun.chunk import RrdReader

    out = Path(out)
    missing = [str(p) for p in parts if not Path(p).is_file()]
    if missing or not parts:
        raise RerunSinkError(f"cannot merge into {out}: missing {', '.join(missing) or 'parts'}")
    tmp = out.with_name(f".{out.stem}.merging.rrd")
    cmd = [sys.executable, "-m", "rerun", "rrd", "merge", *map(str, parts), "-o", str(tmp)]
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=timeout_s, stdin=subprocess.DEVNULL
        )
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
            raise RerunSinkError(f"rerun rrd merge exited {proc.returncode}: {last}")
        if not RrdReader(tmp).recordings():
            raise RerunSinkError("rerun rrd merge found no recording in the parts")
    except (OSError, ValueError, subprocess.TimeoutExpired) as exc:
        tmp.unlink(missing_ok=True)
        raise RerunSinkError(f"cannot merge {len(parts)} recordings into {out}: {exc}") from exc
    except RerunSinkError as exc:
        tmp.unlink(missing_ok=True)
        raise RerunSinkError(f"cannot merge {len(parts)} recordings into {out}: {exc}") from None
    os.replace(tmp, out)
