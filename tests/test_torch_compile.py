"""The generated torch code works under torch.compile (the default inductor backend)."""

import torch

import cartan
from conftest import GEN_DIR


def test_generated_torch_module_compiles_and_matches_eager():
    car = cartan.load_frame(GEN_DIR / "car_torch.py")
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(64, 6, generator=gen, dtype=torch.float64)
    u = torch.randn(64, 2, generator=gen, dtype=torch.float64)
    d = torch.randn(64, 6, generator=gen, dtype=torch.float64)

    def step(x, u, d):
        xbar, ubar = car.canonicalize(x, u)
        return xbar, ubar, car.reconstruct(x, d)

    compiled = torch.compile(step, fullgraph=True)
    for eager, comp in zip(step(x, u, d), compiled(x, u, d)):
        torch.testing.assert_close(comp, eager)
