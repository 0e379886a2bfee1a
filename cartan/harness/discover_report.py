"""The report of ``cartan discover``: every candidate tried, with its defect, kept or refused and
why (Markdown for people, JSON for programs), and the check of the written spec."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from cartan.harness.discover import Discovery

__all__ = ["Verification", "markdown", "as_json", "summary_lines"]


@dataclass
class Verification:
    """What became of the written spec: derived (time) and checked against the simulator."""

    derived: bool
    derive_seconds: float = float("nan")
    check_passed: bool = False
    check_error: float = float("nan")  # check-symmetry's largest error and residual
    check_pairs: int = 0
    message: str = ""  # a derivation error, or the check's verdict line


def _g(v) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.2e}"


def _num(v):
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else float(v)


def summary_lines(d: Discovery, verification: Verification | None = None) -> list[str]:
    names = d.state_names
    lines = [f"group: {_group_text(d)}"]
    if d.found:
        for g in d.group:
            lines.append(f"  {g.label}")
        lines.append("cross-section: " + "; ".join(d.section.choices))
        moved = [g for g in d.group if g.moves_control()]
        lines.append("controls: " + ("transformed by " + ", ".join(g.label for g in moved)
                                     if moved else "unchanged by the group"))
    lines.append(f"candidates: {len(d.candidates)} tried, {sum(c.kept for c in d.candidates)} "
                 f"kept; largest defect kept {_g(d.kept_defect())}, smallest refused "
                 f"{_g(d.refused_defect())} (tolerance {d.settings.tol:g})")
    angles = [names[i] for i in d.angle_valued]
    if angles:
        lines.append("2 pi shift is a symmetry of: " + ", ".join(angles))
    if verification is not None:
        if not verification.derived:
            lines.append(f"spec: NOT derived: {verification.message}")
        else:
            lines.append(f"spec: derived in {verification.derive_seconds:.1f} s; check-symmetry "
                         f"{'OK' if verification.check_passed else 'FAILED'} on "
                         f"{verification.check_pairs} pairs (largest error "
                         f"{_g(verification.check_error)})")
    lines.append(f"time: {d.seconds:.1f} s ({d.steps} steps, {d.sets} state sets)")
    return lines


def _group_text(d: Discovery) -> str:
    from cartan.harness.discover import _group_name

    return _group_name(d.group) if d.found else "none found (no candidate holds)"


def markdown(d: Discovery, command: str, spec_path: str | None,
             verification: Verification | None) -> str:
    s, names = d.settings, d.state_names
    out = [f"# cartan discover: {d.env}", "",
           f"Command: `{command}`", "",
           f"Settings: seed {s.seed}; {len(d.states)} states (random-policy rollouts of 1 to "
           f"{s.rollout_steps} steps); horizon {s.horizon}; tolerance {s.tol:g} on the largest "
           f"defect (absolute, in the observation's units); translations and scalings tested "
           f"from 0.1 to {s.max_scale:g} times the data's spread; angles uniform in (-pi, pi]."]
    if d.env_kwargs:
        out += ["", f"gymnasium.make keyword arguments: `{json.dumps(d.env_kwargs, sort_keys=True)}`"
                + (f" (added so that the observation is the state: "
                   f"`{json.dumps(d.added_kwargs, sort_keys=True)}`)" if d.added_kwargs else "")]
    out += ["", f"Time: {d.seconds:.1f} s, {d.steps} simulator steps, {d.sets} state sets.", "",
            "## Result", ""]
    out += [f"- {line}" for line in summary_lines(d, verification)]
    if spec_path:
        out += ["", f"Spec: `{spec_path}`"]
    if d.notes:
        out += ["", "Notes:", ""] + [f"- {t}" for t in d.notes]
    out += ["", "## What the states show", "",
            f"- constant in every state: {', '.join(names[i] for i in d.constant) or 'none'}",
            "- pairs on a circle (x_i^2 + x_j^2 constant): "
            + (", ".join(f"({names[i]}, {names[j]}) = {r2:g}" for i, j, r2 in d.circles) or "none"),
            f"- 2 pi shift is a symmetry of: {', '.join(names[i] for i in d.angle_valued) or 'none'}"]
    if d.lie is not None:
        lie = d.lie
        out += ["", "## First-order analysis", "",
                f"{lie.samples} states and controls, {lie.unknowns} unknowns (A, b, C); the null "
                f"space is {lie.nullity}-dimensional (singular values below {lie.threshold:.2e}, "
                f"{s.lie_threshold:g} of the largest); the smallest singular values:", "",
                " ".join(f"{v:.2e}" for v in lie.singular_values[:12]), "",
                f"({lie.seconds:.1f} s)"]
    out += ["", "## Every candidate", "",
            "| family | candidate | defect (max) | median | states | kept | why |",
            "|---|---|---|---|---|---|---|"]
    for c in d.candidates:
        label = c.label.replace("|", "\\|")
        out.append(f"| {c.family} | {label} | {_g(c.defect)} | {_g(c.median)} | {c.states} "
                   f"| {'yes' if c.kept else 'no'} | {c.reason.replace('|', '/')} |")
    return "\n".join(out) + "\n"


def as_json(d: Discovery, command: str, spec_path: str | None,
            verification: Verification | None) -> str:
    s = d.settings
    lie = d.lie
    data = {
        "format": "cartan-discover", "version": 1, "command": command, "env": d.env,
        "env_kwargs": d.env_kwargs, "added_env_kwargs": d.added_kwargs,
        "state_names": list(d.state_names), "control_names": list(d.control_names),
        "settings": {k: getattr(s, k) for k in ("states", "rollout_steps", "horizon", "tol",
                                                 "seed", "max_scale", "tries", "min_states",
                                                 "lie_samples", "lie_threshold", "delta")},
        "seconds": d.seconds, "steps": d.steps, "state_sets": d.sets,
        "constant": [d.state_names[i] for i in d.constant],
        "circle_pairs": [[d.state_names[i], d.state_names[j], r2] for i, j, r2 in d.circles],
        "two_pi_shift_symmetric": [d.state_names[i] for i in d.angle_valued],
        "first_order": None if lie is None else {
            "samples": lie.samples, "unknowns": lie.unknowns, "nullity": lie.nullity,
            "threshold": lie.threshold,
            "smallest_singular_values": [float(v) for v in lie.singular_values],
            "seconds": lie.seconds},
        "group": [{"kind": g.kind, "label": g.label, "freqs": list(g.freqs),
                   "generator": np.asarray(g.hat).tolist(),
                   "control_generator": np.asarray(g.control).tolist()} for g in d.group],
        "cross_section": None if d.section is None else d.section.choices,
        "largest_kept_defect": _num(d.kept_defect()),
        "smallest_refused_defect": _num(d.refused_defect()),
        "candidates": [c.as_dict() for c in d.candidates],
        "notes": d.notes, "spec": spec_path,
        "verification": None if verification is None else {
            "derived": verification.derived, "derive_seconds": _num(verification.derive_seconds),
            "check_passed": verification.check_passed,
            "check_error": _num(verification.check_error), "check_pairs": verification.check_pairs,
            "message": verification.message},
    }
    return json.dumps(data, indent=1, sort_keys=False) + "\n"
