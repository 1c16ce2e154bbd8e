"""What a calibration writes: ``calibration.json``, ``parameters.yaml``, ``measured_vs_predicted.png``.

``calibration.json``: ``{"parameters": {NAME: {"value", "std", "low", "high"}}, "residuals":
{"before": {...}, "after": {...}}, "meta": {...}}`` — values in the parameter's unit (``std``
and the interval ``null`` for a parameter the readings do not determine; ``meta.identifiable``
says which), residual figures as ``services.tools.calibrate.stats`` defines them, and in
``meta`` the start values, the loss, the optimiser's status and counts, ``s2`` and the
condition number. Nothing in it depends on the machine or on ``--jobs`` (no times, no paths
beyond the day files' names), so two runs on the same inputs write the same bytes.

``parameters.yaml``: the fitted values as a ``parameters:`` block of a line config, only
those fitted, ready to merge into the config's own ``parameters:`` block.
"""

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import numpy.typing as npt  # noqa: E402
import yaml  # noqa: E402

from schemas.measurements import FrictionReading  # noqa: E402
from services.tools.calibrate.fit import FitResult  # noqa: E402

FloatArray = npt.NDArray[np.float64]

INTERFACE_TITLES = {"gauge_face": "gauge face (flange)", "top_of_rail": "top of rail (tread)"}


def calibration_json(
    fit: FitResult, start: dict[str, float], before: dict[str, Any], after: dict[str, Any],
    days: list[str], readings: int, other_rows: int,
) -> dict[str, Any]:
    """The document of ``calibration.json`` (module docs)."""
    return {
        "parameters": {
            name: {"value": e.value, "std": e.std, "low": e.low, "high": e.high}
            for name, e in fit.estimates.items()
        },
        "residuals": {"before": before, "after": after},
        "meta": {
            "start": start,
            "identifiable": {name: e.identifiable for name, e in fit.estimates.items()},
            "ill_conditioned": fit.ill_conditioned,
            "condition_number": fit.condition if np.isfinite(fit.condition) else None,
            "s2": fit.s2 if np.isfinite(fit.s2) else None,
            "s2_definition": "Huber (1981) 7.6: K^2 [sum psi(f)^2 / (m - n)] / mean(psi'(f))^2, "
                             "f = (measured - predicted) / sigma, psi the loss' derivative",
            "loss": fit.loss,
            "f_scale": 1.0,
            "scale": "log: z = ln(value / start); std = value * std_z, [low, high] = "
                     "value * exp(-/+ 1.96 std_z) clipped to the schema's range",
            "cost_before": fit.cost_before,
            "cost_after": fit.cost_after,
            "optimiser": {
                "method": "scipy.optimize.least_squares trf",
                "status": fit.status, "message": fit.message,
                "nfev": fit.nfev, "njev": fit.njev, "model_runs": fit.evaluations,
                "refused_points": fit.refused, "stages": fit.stages,
            },
            "days": days,
            "readings": readings,
            "rows_left_out": other_rows,
        },
    }


def parameters_fragment(values: dict[str, float]) -> dict[str, Any]:
    """``{"parameters": {group: {field: value}}}`` of the fitted values."""
    groups: dict[str, dict[str, float]] = {}
    for name, value in values.items():
        group, field = name.split(".", 1)
        groups.setdefault(group, {})[field] = float(value)
    return {"parameters": groups}


def write_outputs(
    out: Path, document: dict[str, Any], readings: list[FrictionReading], fit: FitResult,
) -> list[Path]:
    """Write the three outputs into ``out``; their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "calibration.json", out / "parameters.yaml", out / "measured_vs_predicted.png"]
    paths[0].write_text(json.dumps(document, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    fragment = parameters_fragment({n: e.value for n, e in fit.estimates.items()})
    header = (
        "# Fitted by lubtwin calibrate (calibration.json holds each value's uncertainty).\n"
        "# Merge into the line config's own `parameters:` block: these keys replace the\n"
        "# values there, the config's other parameters stay.\n"
    )
    paths[1].write_text(header + yaml.safe_dump(fragment, sort_keys=False), encoding="utf-8")
    measured_vs_predicted_figure(readings, fit).savefig(paths[2], dpi=110)
    plt.close("all")
    return paths


def measured_vs_predicted_figure(readings: list[FrictionReading], fit: FitResult) -> Any:
    """Measured against predicted mu, before and after the fit, one row per interface."""
    interfaces = [i for i in INTERFACE_TITLES if any(r.interface == i for r in readings)]
    fig, axes = plt.subplots(len(interfaces), 2, figsize=(10.0, 5.6 * len(interfaces)),
                             squeeze=False)
    measured = np.array([r.mu for r in readings])
    sigma = np.array([r.sigma for r in readings])
    for row, interface in enumerate(interfaces):
        mask = np.array([r.interface == interface for r in readings])
        for col, (label, predicted) in enumerate(
            (("before", fit.predicted_before), ("after", fit.predicted_after))
        ):
            ax = axes[row][col]
            x, y, e = predicted[mask], measured[mask], sigma[mask]
            low = float(min(x.min(), (y - e).min())) - 0.02
            high = float(max(x.max(), (y + e).max())) + 0.02
            ax.plot([low, high], [low, high], color="0.6", lw=1.0, label="measured = predicted")
            ax.errorbar(x, y, yerr=e, fmt="o", ms=4, color="C0" if col == 0 else "C2",
                        ecolor="0.7", elinewidth=0.8, label="readings (±1 sigma)")
            rms = float(np.sqrt(np.mean((y - x) ** 2)))
            ax.set_title(f"{INTERFACE_TITLES[interface]}, {label} the fit: RMS {rms:.4f}")
            ax.set_xlabel("predicted mu (-)")
            ax.set_ylabel("measured mu (-)")
            ax.set_xlim(low, high)
            ax.set_ylim(low, high)
            ax.set_aspect("equal")
            # below the axes, never over the readings
            ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.14), ncols=2, fontsize="small")
    fig.tight_layout()
    return fig
