"""The sinks a command line asks for: ``--viewer`` and ``--publish`` turned into sink objects.

Kept apart from :mod:`iloco.sinks` so that the contract stays free of the optional packages:
rerun-sdk and foxglove-sdk are imported only when their sink is made.
"""

from __future__ import annotations

from iloco.sinks import Sink

PUBLISHERS = ("foxglove", "jsonl")


def publisher_names(publish: list[str] | None) -> list[str]:
    """``--publish`` values, repeated or comma-separated (``jsonl,foxglove``), one name each."""
    return [name.strip() for item in publish or [] for name in item.split(",") if name.strip()]


def _pick(options: dict, prefix: str) -> dict:
    """``prefix_name`` options (e.g. ``foxglove_port=0``) as keyword arguments (``port=0``)."""
    head = f"{prefix}_"
    return {k[len(head) :]: v for k, v in options.items() if k.startswith(head) and v is not None}


def make_sinks(
    viewer: str | None = None, publish: list[str] | None = None, **options
) -> list[Sink]:
    """The sinks for ``--viewer VIEWER`` and ``--publish NAME`` (repeatable).

    ``viewer``: None, ``"web"`` (rerun's web viewer on localhost), ``"native"`` (spawns the rerun
    viewer), ``"rrd:PATH"`` (a saved recording), or several comma-separated.
    ``publish``: ``"foxglove"`` (WebSocket, default port 8765) and/or ``"jsonl"`` (JSON-lines
    over TCP, default port 8766), repeated or comma-separated.
    ``options``: ``host`` (for every server; 127.0.0.1 unless asked), ``foxglove_port``,
    ``jsonl_port``, ``rerun_grpc_port``, ``rerun_web_port``, ``open_browser``, and any
    ``rerun_*`` / ``foxglove_*`` / ``jsonl_*`` keyword of the sink's constructor.
    A server whose port is taken raises here, before the run starts, not in the loop.
    """
    sinks: list[Sink] = []
    try:
        _make(sinks, viewer, publish, options)
    except BaseException:
        for sink in sinks:  # the ones made before the failure: free their ports
            close = getattr(sink, "close", None)
            if close is not None:
                close()
        raise
    return sinks


def _make(sinks: list[Sink], viewer: str | None, publish: list[str] | None, options: dict) -> None:
    host = options.get("host") or "127.0.0.1"
    publish = publisher_names(publish)
    unknown = [p for p in publish or [] if p not in PUBLISHERS]
    if unknown:
        raise ValueError(f"unknown --publish {', '.join(unknown)}: choose from {PUBLISHERS}")
    if viewer:
        from iloco.viz.rerun_sink import RerunSink

        kwargs = _pick(options, "rerun")
        if options.get("open_browser") is not None:
            kwargs["open_browser"] = bool(options["open_browser"])
        sinks.append(RerunSink(viewer, host=host, **kwargs))
    for name in dict.fromkeys(publish or []):  # each once, in the order asked
        if name == "foxglove":
            from iloco.publish.foxglove import FoxgloveSink

            kwargs = _pick(options, "foxglove")
            sinks.append(FoxgloveSink(host=host, **kwargs))
        elif name == "jsonl":
            from iloco.publish.jsonlines import JsonLinesSink

            kwargs = _pick(options, "jsonl")
            sinks.append(JsonLinesSink(host=host, **kwargs))


def addresses(sinks: list[Sink]) -> list[str]:
    """Where to open or connect to each server among ``sinks``, one line each, for the user."""
    lines = []
    for sink in sinks:
        name = type(sink).__name__
        if name == "RerunSink" and getattr(sink, "page", None):
            lines.append(f"rerun web viewer: {sink.page}")
        elif name == "FoxgloveSink":
            lines.append(f"Foxglove WebSocket: ws://{sink.host}:{sink.port}")
        elif name == "JsonLinesSink":
            lines.append(f"JSON-lines poses: tcp://{sink.server.host}:{sink.server.port}")
    return lines


def exposure_warning(host: str) -> str | None:
    """The warning every user must see when the output servers listen beyond this computer."""
    import ipaddress

    try:
        if host == "localhost" or ipaddress.ip_address(host).is_loopback:
            return None
    except ValueError:  # a host name: it may well reach beyond this computer
        pass
    return (
        f"Warning: the viewer and publishers listen on {host} with no authentication: anyone "
        "who can reach this computer there can watch the session."
    )
