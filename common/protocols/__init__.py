"""Protocols the services run, as pure classes fed by events that return decisions.

None of them touches the bus: a service decodes a message, calls one of these, and acts on
the answer. Each is tested without a bus.
"""
