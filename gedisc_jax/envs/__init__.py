"""Environments behind one pure, batched interface (``base.Env``): jitted physics (``brax``, ``gymnax``) and
host-stepped engines (``gymnasium``, ``atari``: ALE); ``registry.make_env`` picks the adapter."""
