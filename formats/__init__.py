"""Every file of ours, one module a format: what it holds, how it is written, read and checked.

- recordings (MCAP, schemas/TOPICS.md): ``recording`` (the in-memory ``Recording``),
  ``recording_writer``, ``recording_reader``, ``recording_io`` (the three together), ``salvage``
  (what a damaged file still holds), ``schema_check`` (embedded schemas against ours);
- runs (MCAP, schemas/RUNS.md): ``run_file``;
- action priors (.npz): ``priors_file``; shape models (.npz): ``shape_file``; the checks both model
  files share (finite, bounded, typed metadata): ``model_check``;
- the files the package ships for its defaults: ``bundled``.

Every reader of a format goes through its module, so no reader knows a format on its own.
Imports ``schemas``, ``tracking`` and ``common`` only (tests/test_architecture.py)."""
