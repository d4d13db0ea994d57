"""Offline research code: the paper's metrics and statistics, study analysis (the trial table,
figures, the report), the stability analysis, subtask labels, simulated studies and their
calibration, datasets, classifier training (torch) and evaluation.

Nothing here runs in the controller process; scipy, matplotlib and torch are allowed. The
command line (`phrilab simulate`, `analyze`, `train`, `evaluate`, `metrics`, `stability`,
`label`) and the server's research routes call into it.
"""
