"""Environment adapters: JAX envs step inside scan, host envs in a Python loop (later)."""
