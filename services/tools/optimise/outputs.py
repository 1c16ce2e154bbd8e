"""What ``lubtwin optimise`` writes: the result JSON, the front figure, a settings fragment.

- ``optimise.json``: the ``OptimiseResult``;
- ``front.png``: grease per day against coverage of every evaluated set, the front drawn
  through the non-dominated ones, today's and the proposal marked (matplotlib, Agg);
- ``settings.yaml``: the proposal's changes as a replay override file
  (``lubricators: {id: change}``, ``services.tools.replay.overrides``): replay a day with it
  (``lubtwin replay --override``) to check it; applying it to the units is a separate,
  explicit step through the command path.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import yaml  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from schemas.optimise import OptimiseResult  # noqa: E402
from services.tools.optimise.result import describe  # noqa: E402

DPI = 110


def front_figure(result: OptimiseResult) -> Figure:
    """Grease per day (g) against coverage (%), the front, today and the proposal.

    The grease axis ends at 1.5 times the larger of today's and the proposal's grease: sets
    beyond it (e.g. every unit at its most) sit on the right edge as triangles, named with
    their grease.
    """
    fig, ax = plt.subplots(figsize=(8.0, 5.0))
    marked = [p.grease_g_per_day for p in result.evaluated if p.label in ("today", "proposed")]
    x_max = 1.5 * max(marked + [1.0])

    def x(value: float) -> float:
        return min(value, x_max)

    inside = [p for p in result.evaluated if p.grease_g_per_day <= x_max]
    beyond = [p for p in result.evaluated if p.grease_g_per_day > x_max]
    ax.scatter([p.grease_g_per_day for p in inside], [100.0 * p.coverage for p in inside],
               s=14, color="0.7", label="evaluated settings")
    ax.plot([x(p.grease_g_per_day) for p in result.front],
            [100.0 * p.coverage for p in result.front],
            "-o", color="tab:blue", markersize=4, label="front (less grease, more coverage)")
    for p in beyond:
        ax.scatter([x_max], [100.0 * p.coverage], marker=">", s=40, color="0.4", zorder=3)
        ax.annotate(f"{p.label}: {p.grease_g_per_day:,.0f} g/day", (x_max, 100.0 * p.coverage),
                    textcoords="offset points", xytext=(-8, 6), ha="right", fontsize=7)
    for label, marker, color in (("today", "s", "tab:red"), ("proposed", "*", "tab:green")):
        chosen = [p for p in result.evaluated if p.label == label]
        if chosen:
            ax.scatter([p.grease_g_per_day for p in chosen], [100.0 * p.coverage for p in chosen],
                       s=120, marker=marker, color=color, zorder=4, label=label)
    ax.set_xlim(0.0, x_max * 1.02)
    ax.set_xlabel("grease per day, flange grease + top-of-rail product (g/day)")
    ax.set_ylabel("coverage of the feasible targets (%)")
    days = result.horizon.days
    ax.set_title(f"line {result.line}: grease per day against coverage "
                 f"({result.horizon.passages} passages, {days:g} day{'s' if days != 1 else ''})")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return fig


def write_front_png(result: OptimiseResult, path: Path) -> Path:
    """Write ``front_figure`` as a PNG."""
    fig = front_figure(result)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def settings_fragment(result: OptimiseResult) -> dict[str, dict[str, object]]:
    """The proposal's changes as a replay override file's content (unchanged ones left out)."""
    return {"lubricators": {
        lub.id: lub.change.model_dump(exclude_none=True)
        for lub in result.lubricators if lub.change is not None
    }}


def write_outputs(result: OptimiseResult, out_dir: Path, *, figure: bool = True) -> list[Path]:
    """Write ``optimise.json``, ``settings.yaml`` and (``figure``) ``front.png`` into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    files = [out_dir / "optimise.json", out_dir / "settings.yaml"]
    files[0].write_text(result.model_dump_json(indent=2) + "\n", encoding="utf-8")
    header = (f"# lubtwin optimise: line {result.line}, the proposal's changes as a replay "
              "override file\n# (lubtwin replay --override); not applied to any unit.\n")
    files[1].write_text(header + yaml.safe_dump(settings_fragment(result), sort_keys=True),
                        encoding="utf-8")
    if figure:
        files.append(write_front_png(result, out_dir / "front.png"))
    return files


def summary_table(result: OptimiseResult) -> str:
    """The printed summary: per lubricator today's and the proposal, totals, infeasible ones."""
    rows = [f"{'lubricator':<12} {'today':>8} {'proposed':>9} {'g/day today':>12} "
            f"{'g/day prop.':>12} {'life days':>10}"]
    for lub in result.lubricators:
        life = lub.proposed_reservoir_life_days
        rows.append(
            f"{lub.id:<12} {describe(lub.today):>8} {describe(lub.proposed):>9} "
            f"{lub.today_grease_g_per_day:>12.1f} {lub.proposed_grease_g_per_day:>12.1f} "
            f"{'never' if life is None else f'{life:.0f}':>10}"
        )
    t, p = result.today, result.proposed
    rows += [
        "",
        f"{'':<22}{'today':>12}{'proposed':>12}",
        f"{'grease g/day':<22}{t.grease_g_per_day:>12.1f}{p.grease_g_per_day:>12.1f}",
        f"{'top-of-rail g/day':<22}{t.tor_product_g_per_day:>12.1f}{p.tor_product_g_per_day:>12.1f}",
        f"{'feasible targets met':<22}{f'{t.targets_met}/{t.targets_feasible}':>12}"
        f"{f'{p.targets_met}/{p.targets_feasible}':>12}",
        f"{'coverage':<22}{t.coverage:>12.1%}{p.coverage:>12.1%}",
        f"{'adhesion margin mu':<22}{t.adhesion_margin_mu:>12.3f}{p.adhesion_margin_mu:>12.3f}",
        f"{'shortest reservoir':<22}{_days(t.min_reservoir_life_days):>12}"
        f"{_days(p.min_reservoir_life_days):>12}",
    ]
    rows += ["", "front (no evaluated set has less grease and more coverage):",
             f"  {'grease g/day':>12} {'coverage':>9} {'targets met':>12}  set"]
    rows += [
        f"  {p.grease_g_per_day:>12.1f} {p.coverage:>9.1%} "
        f"{f'{p.targets_met}/{result.proposed.targets_feasible}':>12}  {p.label}"
        for p in result.front
    ]
    if result.infeasible:
        rows.append("")
        rows.append(f"{len(result.infeasible)} target(s) cannot be met:")
        rows += [f"  {i.target} [{i.code}]: {i.reason}" for i in result.infeasible]
    rows.append(f"\n{result.runs} what-if runs in {result.rounds} rounds, {result.elapsed_s:.1f} s")
    return "\n".join(rows)


def _days(value: float | None) -> str:
    return "never" if value is None else f"{value:.0f} d"
