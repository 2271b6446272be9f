"""A run folder's files, written durably and read back: ``folder`` (file names, the one atomic write, output-folder
checks), ``episodes`` (the append-only episode table), ``steps`` (``steps.parquet``) and ``summary`` (the paper tables).

Of the project it imports ``simpler_scale.core`` only, so ``analysis`` reads results without a model or a simulator.
"""
