"""CLI sub-commands.

Each command lives in its own module with two functions:
``add_arguments(parser)`` (cheap: no heavy imports) and ``run(args) -> int``
(imports what it needs lazily), so that ``pvbench --help`` starts fast.
``COMMANDS`` maps the command name to ``(module, one-line help)``.
"""

from __future__ import annotations

from pvbench.errors import PvbenchError

COMMANDS: dict[str, tuple[str, str]] = {
    "render": ("pvbench.commands.render", "render an occluded, pose-labelled dataset (BOP format)"),
    "train": ("pvbench.commands.train", "train a PVNet variant on a dataset"),
    "pretrain": ("pvbench.commands.pretrain", "pretrain the shared encoder on pvbench's own renders"),
    "predict": ("pvbench.commands.predict", "predict poses in images with a trained model"),
    "export": ("pvbench.commands.export", "export a trained network to ONNX (with int8 quantisation)"),
    "evaluate": ("pvbench.commands.evaluate", "score trained models (and the oracle) on the protocols"),
    "tables": ("pvbench.commands.tables", "paper-style tables and figures from evaluation results"),
    "check": ("pvbench.commands.check", "check a dataset's files and labels"),
    "models": ("pvbench.commands.models", "list the object models and their keypoints"),
    "bench": ("pvbench.commands.bench", "speed and memory benchmarks"),
    "task": ("pvbench.commands.task", "closed-loop robot tasks on the pose estimates (dock)"),
}


def parse_range(text: str, name: str, cast=float) -> tuple:
    """``"a"`` or ``"MIN:MAX"`` -> ``(a, a)`` / ``(MIN, MAX)``, each cast; ``name`` is the flag's, for errors."""
    parts = str(text).split(":")
    try:
        vals = [cast(v) for v in parts]
    except ValueError:
        raise PvbenchError(f"--{name} '{text}': expected a value or MIN:MAX") from None
    if len(vals) not in (1, 2) or vals[0] > vals[-1]:
        raise PvbenchError(f"--{name} '{text}': expected a value or MIN:MAX with MIN <= MAX")
    return vals[0], vals[-1]
