"""A small, policy-agnostic websocket policy server (openpi-style) and its client.

Do-better-than-openpi points: one policy *session per connection* (a memory policy's bank is
never shared between robots), ``reset`` is a real message that reaches the server, and inference
runs in a worker thread so the event loop keeps answering pings and other connections.
"""
