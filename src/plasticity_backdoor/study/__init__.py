"""Running cases and studies: the one case builder (cases), the host loop over jitted chunks for
every algorithm (loop), grids, the resumable store, the executor, the provider zoo, the in-flight
checkpoint and the memory a batch needs (resources)."""
