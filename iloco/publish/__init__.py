"""Live outputs for other programs, ROS-free: a JSON-lines pose stream over TCP
(:mod:`iloco.publish.jsonlines`, standard library only) and a Foxglove WebSocket server
(:mod:`iloco.publish.foxglove`, the ``publish`` extra); both are :class:`iloco.sinks.Sink`
objects. :mod:`iloco.publish.common` holds what they and the rerun viewer share.
"""
