"""Small shared helpers every group may import: file I/O, stage I/O, the CLI bridge, the JAX compile cache,
the mjx warning filter, quaternions. Imports nothing else of gaphl."""
