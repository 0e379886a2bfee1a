"""Dynamics-learning harness: environments, data collection and (later) training.

Layering: modules here import numpy, torch, gymnasium, highway_env and tqdm, and nothing from
the rest of :mod:`cartan` except :mod:`cartan.harness` itself.
"""
