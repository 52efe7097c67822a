"""Running cases and studies: the host loop over jitted chunks (runner), grids, the resumable store,
the executor, the provider zoo and the memory a batch needs (resources)."""
