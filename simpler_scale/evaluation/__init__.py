"""Playing a run's episodes into its folder: the run configuration, the episode plan and sweep grid, the lock-step
episode worker, the executors (in-process and Ray), the run folder's lock and claim, Rerun recordings, and the exit
codes the commands share.

May import ``simpler_scale.core``, ``simpler_scale.results``, ``envs`` and ``policies``; never ``analysis`` or an
entry point.
"""
