"""How the reconstruction's compiled programs run: batches in slots over the devices and host threads
(``_batching``), programs compiled ahead in worker threads (``_ahead``), the whole reconstruction as one device
program (``_device``) and the working-memory estimate checked before compiling (``_memory``). Internal to the
reconstruction stage: its names are exported from :mod:`softshape_jax.reconstruction` (no imports here, so the
stage's modules may import these in any order)."""
