"""Offline evaluation (`hotfloc evaluate`): paper-protocol metrics (metrics.py), ground truth
(ground_truth.py), the replay runner (runner.py), JSON / Markdown report (report.py), plots
(plots.py) and the peer baselines (peers/)."""
