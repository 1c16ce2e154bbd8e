"""What a calibration writes: ``calibration.json``, ``parameters.yaml``, the figures.

``calibration.json``: ``{"parameters": {NAME: {"value", "std", "low", "high"}}, "residuals":
{"before": {...}, "after": {...}}, "meta": {...}}`` — values in the parameter's unit. With the
posterior sampled (the default, ``services.tools.calibrate.posterior``): ``value`` the
posterior median, ``std`` its standard deviation, ``[low, high]`` the central 95 % credible
interval, and ``meta.posterior`` the correlation matrix of ``ln(value)`` (``names`` give its
order), the model runs, the check of the surrogate (``validated``, importance share, largest
error in sigma) and the sampler's settings. ``meta.least_squares`` keeps the optimum with its
Jacobian (Laplace) std and 95 % interval (``std`` and the interval ``null`` for a parameter the
readings do not determine; ``meta.identifiable`` says which); without the posterior those are
the reported values. Residual figures (``services.tools.calibrate.stats``) are those of the
start and of the least-squares optimum; in ``meta`` also the start values, the loss, the
optimiser's status and counts, ``s2`` and the condition number. Nothing in it depends on
the machine or on ``--jobs`` (no times, no paths
beyond the day files' names), so two runs on the same inputs write the same bytes.

``parameters.yaml``: the reported values (posterior medians, or the optimum) as a
``parameters:`` block of a line config, only those fitted, ready to merge into the config's
own ``parameters:`` block.

``posterior_samples.npz`` (with the posterior): ``names``, ``values`` (the sample, a row per
draw, in the parameters' units), ``log_likelihood`` (the surrogate's, per draw) and
``temperature``, for other plots or a joint credible region.

Figures: ``measured_vs_predicted.png`` (before and after the fit) and, with the posterior,
``posterior.png``: a corner plot of the sample (each parameter's histogram with its median
and credible interval on the diagonal, the pairs' scatter below it, the correlation in each
panel, the least-squares optimum marked).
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
from services.tools.calibrate.posterior import (  # noqa: E402
    BURN,
    LEVEL,
    STEPS,
    THIN,
    WALKERS_PER_PARAMETER,
    PosteriorResult,
)
from services.tools.calibrate.restart import Restart  # noqa: E402

FloatArray = npt.NDArray[np.float64]

INTERFACE_TITLES = {"gauge_face": "gauge face (flange)", "top_of_rail": "top of rail (tread)"}


def calibration_json(
    fit: FitResult, start: dict[str, float], before: dict[str, Any], after: dict[str, Any],
    days: list[str], readings: int, other_rows: int, posterior: PosteriorResult | None = None,
    restarted: Restart | None = None,
) -> dict[str, Any]:
    """The document of ``calibration.json`` (module docs)."""
    least_squares = {
        name: {"value": e.value, "std": e.std, "low": e.low, "high": e.high}
        for name, e in fit.estimates.items()
    }
    reported = least_squares if posterior is None else {
        name: {"value": m.median, "std": m.std, "low": m.low, "high": m.high}
        for name, m in posterior.marginals.items()
    }
    return {
        "parameters": reported,
        "residuals": {"before": before, "after": after},
        "meta": {
            "reported": "least_squares" if posterior is None else "posterior",
            "least_squares": least_squares,
            "posterior": None if posterior is None else posterior_meta(posterior),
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
                "restart": None if restarted is None else {
                    "why": "the readings stayed more than 3 sigma off (RMS) after the first fit",
                    "design_runs": restarted.design_runs, "best_design_cost": restarted.best_cost,
                    "first_fit_runs": restarted.first_runs,
                    "first_fit_cost": restarted.first_cost, "kept": restarted.kept,
                },
            },
            "days": days,
            "readings": readings,
            "rows_left_out": other_rows,
        },
    }


def posterior_meta(posterior: PosteriorResult) -> dict[str, Any]:
    """``meta.posterior`` of ``calibration.json`` (module docs)."""
    return {
        "value": "median",
        "interval": f"central {LEVEL:.0%} credible interval (quantiles "
                    f"{(1 - LEVEL) / 2:.3f} and {(1 + LEVEL) / 2:.3f})",
        "names": list(posterior.names),
        "correlation": [[round(float(c), 6) for c in row] for row in posterior.correlation],
        "correlation_of": "ln(value), Pearson, over the sample",
        "validated": posterior.validated,
        "importance_share": _finite(posterior.ess_share),
        "surrogate_max_error_sigma": _finite(posterior.max_error_sigma),
        "crowded_edges": list(posterior.crowded),
        "best_draw_rms_normalised": _finite(posterior.best_rms_normalised),
        "fitting_runs_elsewhere": posterior.fitting_elsewhere,
        "model_runs": posterior.model_runs,
        "rounds": posterior.rounds,
        "samples": len(posterior.samples_z),
        "acceptance": round(posterior.acceptance, 6),
        "temperature": posterior.temperature,
        "sampler": f"emcee EnsembleSampler (stretch move), {WALKERS_PER_PARAMETER} walkers per "
                   f"parameter, {STEPS} steps, burn-in {BURN}, thin {THIN}, on a thin-plate "
                   "spline surrogate checked by model runs at its draws",
        "prior": "uniform in ln(value) within a factor 10 of the start and the schema's range",
        "box": {
            name: [float(lo), float(hi)] for name, lo, hi in zip(
                posterior.names, posterior.box_low, posterior.box_high, strict=True)
        },
    }


def _finite(value: float) -> float | None:
    return float(value) if np.isfinite(value) else None


def parameters_fragment(values: dict[str, float]) -> dict[str, Any]:
    """``{"parameters": {group: {field: value}}}`` of the fitted values."""
    groups: dict[str, dict[str, float]] = {}
    for name, value in values.items():
        group, field = name.split(".", 1)
        groups.setdefault(group, {})[field] = float(value)
    return {"parameters": groups}


def write_outputs(
    out: Path, document: dict[str, Any], readings: list[FrictionReading], fit: FitResult,
    posterior: PosteriorResult | None = None,
) -> list[Path]:
    """Write the outputs into ``out`` (the corner plot only with a posterior); their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "calibration.json", out / "parameters.yaml", out / "measured_vs_predicted.png"]
    paths[0].write_text(json.dumps(document, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    fragment = parameters_fragment({n: p["value"] for n, p in document["parameters"].items()})
    header = (
        "# Fitted by lubtwin calibrate (calibration.json holds each value's uncertainty).\n"
        "# Merge into the line config's own `parameters:` block: these keys replace the\n"
        "# values there, the config's other parameters stay.\n"
    )
    paths[1].write_text(header + yaml.safe_dump(fragment, sort_keys=False), encoding="utf-8")
    measured_vs_predicted_figure(readings, fit).savefig(paths[2], dpi=110)
    plt.close("all")
    if posterior is not None:
        paths.append(out / "posterior_samples.npz")
        np.savez_compressed(
            paths[-1], names=np.array(posterior.names),
            values=_sample_values(posterior),
            log_likelihood=posterior.log_likelihood, temperature=posterior.temperature,
        )
        paths.append(out / "posterior.png")
        corner_figure(posterior, fit).savefig(paths[-1], dpi=100)
        plt.close("all")
    return paths


def _sample_values(posterior: PosteriorResult) -> FloatArray:
    """The sample in each parameter's unit (rows: samples)."""
    start = np.array(posterior.start, dtype=np.float64)
    return np.asarray(start * np.exp(posterior.samples_z), dtype=np.float64)


def corner_figure(posterior: PosteriorResult, fit: FitResult) -> Any:
    """A corner plot of the posterior sample (module docs), in each parameter's unit."""
    names = posterior.names
    n = len(names)
    values = _sample_values(posterior)
    optimum = [fit.estimates[name].value for name in names]
    fig, axes = plt.subplots(n, n, figsize=(2.4 * n + 1.0, 2.4 * n + 1.0), squeeze=False)
    for i in range(n):
        for j in range(n):
            ax = axes[i][j]
            if j > i:
                ax.set_axis_off()
                continue
            if i == j:
                m = posterior.marginals[names[i]]
                ax.hist(values[:, i], bins=40, color="C0", alpha=0.7)
                for x, style in ((m.low, ":"), (m.median, "-"), (m.high, ":")):
                    ax.axvline(x, color="k", ls=style, lw=0.9)
                ax.axvline(optimum[i], color="C3", lw=0.9)
                ax.set_yticks([])
                ax.set_title(f"{names[i].split('.', 1)[1]}\n{m.median:.4g} "
                             f"[{m.low:.4g}, {m.high:.4g}]", fontsize="small")
            else:
                ax.plot(values[:, j], values[:, i], ",", color="C0", alpha=0.4)
                ax.plot(optimum[j], optimum[i], "x", color="C3")
                ax.text(0.04, 0.9, f"r = {posterior.correlation[i][j]:+.2f}",
                        transform=ax.transAxes, fontsize="small")
            if i == n - 1:
                ax.set_xlabel(names[j], fontsize="small")
            if j == 0 and i > 0:
                ax.set_ylabel(names[i], fontsize="small")
            ax.tick_params(labelsize="x-small")
    state = "validated by" if posterior.validated else "NOT validated by"
    fig.suptitle(f"posterior (median, {LEVEL:.0%} interval dotted; least-squares optimum red); "
                 f"{state} {posterior.model_runs} model runs", fontsize="small")
    fig.tight_layout()
    return fig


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
