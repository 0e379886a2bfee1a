"""A hand-written frame module for loader and model tests: a point on a line, translations.

State (p, v), control (a); the group R acts by p -> p + t. Written by hand from the math (not
by cartan): gamma(x) = -p, gamma^-1(x) = p, rho(x) = v; deltas are invariant under translations,
so reconstruct and reduce_delta are the identity on them.
"""

from __future__ import annotations

from pathlib import Path

CONSTANTS = {
    "STATE_NAMES": '("p", "v")',
    "CONTROL_NAMES": '("a",)',
    "PARAM_NAMES": '("t",)',
    "PARAM_KINDS": '("real",)',
    "REDUCED_NAMES": '("v",)',
    "SPEC": '"specs/line.yaml"',
    "SPEC_SHA256": None,  # filled in by source()
    "BACKEND": None,
}
FUNCTIONS = {
    "gamma": ("state", "-state[..., :1]"),
    "gamma_inv": ("state", "state[..., :1]"),
    "rho": ("state", "state[..., 1:]"),
    "phi": ("group, state", "torch.cat([state[..., :1] + group, state[..., 1:]], dim=-1)"),
    "phi_inv": ("group, state", "phi(-group, state)"),
    "psi": ("group, control", "control + 0 * group"),
    "compose": ("group1, group2", "group1 + group2"),
    "inverse": ("group", "-group"),
    "canonicalize": ("state, control", "rho(state), control"),
    "reconstruct": ("state, delta_bar", "delta_bar + 0 * state"),
    "reduce_delta": ("state, delta", "delta + 0 * state"),
    "sample_group": ("n, generator=None", "torch.randn(n, 1, generator=generator, dtype=torch.float64)"),
}


def source(drop=(), sha="0" * 64, backend="torch") -> str:
    """The module's text, without the names in ``drop``."""
    values = {**CONSTANTS, "SPEC_SHA256": f'"{sha}"', "BACKEND": f'"{backend}"'}
    lines = ["import torch", ""]
    lines += [f"{name} = {value}" for name, value in values.items() if name not in drop]
    for name, (args, body) in FUNCTIONS.items():
        if name not in drop:
            lines += ["", "", f"def {name}({args}):", f"    return {body}"]
    return "\n".join(lines) + "\n"


def write(folder: Path, name: str = "line_torch", **kwargs) -> Path:
    path = Path(folder) / f"{name}.py"
    path.write_text(source(**kwargs))
    return path
