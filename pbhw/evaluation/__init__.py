"""Evaluation: the trial protocol and its runner, the run's manifest and trial logs, the paper's
metrics and the reports, and the sensing check against the sim's ground truth."""
