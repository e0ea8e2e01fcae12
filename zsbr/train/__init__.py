"""Behaviour cloning (BC-RNN-GMM) on the episodes a selection chose, read from the warehouse.

config.py (the run's settings) -> selection.py (which episodes) -> steps.py (their Parquet rows)
-> sequences.py (padded, shuffled batches) -> policy.py / gmm.py (the model) -> trainer.py (the
loop) -> checkpoint.py; run_dir.py names the files of a run directory.
"""
