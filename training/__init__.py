"""Offline pipeline that builds what ``resources/`` ships (needs the ``train`` extra)."""
