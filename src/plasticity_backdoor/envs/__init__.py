"""Environment adapters: JAX envs step inside scan; host envs (Box2D, PyBullet, MuJoCo) in a host loop."""
