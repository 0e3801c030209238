"""Edge–server learning over the network (ZeroMQ): the message schema and its validation.

The transport, ``rivc serve`` and ``rivc edge`` build on :mod:`rivc.edge.protocol`.
"""
