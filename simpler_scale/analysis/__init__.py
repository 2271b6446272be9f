"""The statistics and reports made from finished run folders: ``compare``'s paired differences, ``analyze``'s
uncertainty calibration and the sweep's Table 3.

- ``stats``: Wilson, Newcombe's paired difference, AUROC and its stratified bootstrap (pure numbers, no tables);
- ``runs``: reading a run folder for analysis (one ``Run``, one ``load_run`` with every check);
- ``paired``: pairing two runs by (task, episode_id, seed), the comparison report;
- ``calibration``: success by p_max, AUROCs for failure, uncertainty over time, the analysis report;
- ``sweep_tables``: the sweep's ``table.md`` / ``table.csv`` / ``deltas.md`` / ``table.png`` from its run folders;
- ``plots``: the one way a figure is drawn and saved, and the grouped-bar chart every bar figure uses.

Import rule: this package reads run folders through ``simpler_scale.results`` only (plus pandas, numpy, scipy,
scikit-learn, matplotlib): no torch, no ``simpler_scale.evaluation``, no ``envs`` or ``policies``, so an analysis
never loads a model or a simulator.
"""
