"""The wire contract of a module: every key (``keys``) and every message (``messages``).

Nothing else in amorph formats a key or packs a payload.
"""
