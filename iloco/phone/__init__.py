"""The iPhone link: the iLoco app's wire format, the stream server, and a phone emulator.

``wire`` frames packets, ``access_units`` cuts pictures without delay, ``decoder`` decodes
them off the event loop, ``session`` turns one phone's packets into a recording and a live
source, ``server`` serves the two TCP ports (``iloco serve``), ``emulator`` plays any source
to a server as the app would (``iloco phone replay``).
"""
