"""Running cases: the host loop over jitted chunks (runner); grids, store and zoo come later."""
