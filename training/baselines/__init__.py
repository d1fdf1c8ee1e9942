"""Baselines of the paper's Table II: a deep echo state network and a MoSSNet-style network.

Both train through `tdcr train --model esn|mossnet` into the same run folder as ST-Net
(`training.runs`), so one evaluation compares them all. See docs/baselines.md.
"""
