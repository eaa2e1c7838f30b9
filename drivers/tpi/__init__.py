"""Leica emScon TPI over TCP (port 700): wire.py packets <-> bytes, client.py the Tracker.

Facts and sources: docs/tpi-protocol.md.
"""
