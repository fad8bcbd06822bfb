"""How often does random play swing Acrobot-v1 up? 1,000 episodes of random actions (seed 0),
in lockstep as udrl's warm-up plays them; prints how many end before the 500-step limit.

Usage, from the checkout: python results/probes/random_swings.py
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import udrl

rng = np.random.default_rng(0)
found, _ = udrl.collect_episodes(udrl.make_envs("Acrobot-v1", 1000, rng), None, None, 1.0, rng)
print(f"{sum(e.total_return > -500 for e in found)} of 1000 random episodes swing up")
