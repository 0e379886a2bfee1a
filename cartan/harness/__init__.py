"""Dynamics-learning harness: environments, data collection, training and the experiments.

Layering: environments (``environments``: one module per environment under one registry;
``envs``, ``policies`` and ``rewards`` re-export from it) -> data -> the executor -> training (``train``,
on :mod:`cartan.nn`) -> the experiment runner (``experiment``) -> ``reporting``; ``commands``
is their command line. Besides numpy, torch, gymnasium, highway_env, matplotlib and tqdm, the
harness uses only cartan's public layers: :mod:`cartan.nn`, :func:`cartan.load_frame`,
:mod:`cartan.files` and :mod:`cartan.spec` (for a ``gym:<ID>`` environment's names).
"""
