"""The experiment grids of ``lcbt-reproduce``, read from the data file ``grids.toml`` beside this module.

A grid is a list of :class:`RunSpec`: one ``lcbt-train`` run per (env, algo, attack, seed), under a
*setting* (:data:`SETTING_NAMES`: ``paper``, the paper's own agent settings, or ``reduced``, the faster
setting that 2 shared CPU cores allow) and optionally a *variant* (:data:`VARIANTS`, a named change
from that setting). A run's ``setting`` field names its setting and its ``variant`` field the
results row it lands in: ``"paper"`` for a paper-setting run without a variant, else the variant's
name (``""``: a faster-setting run without one, whose results JSON predate the paper setting). A
variant belongs to one setting (:data:`VARIANT_SETTINGS`).

Examples:
    >>> [spec.name for spec in GRIDS["table1"]()][:4]
    ['slider-ddpg-none-paper-s0', 'slider-ddpg-oracle-paper-s0', 'slider-ddpg-lcbt-paper-s0', 'slider-ddpg-random-paper-s0']
    >>> spec = GRIDS["table1"]()[1]
    >>> spec.setting, spec.frames, spec.table_steps, spec.options[:2]
    ('paper', 400000, (300000, 400000), ('--preset', 'paper'))
    >>> [spec.name for spec in GRIDS["quick"]()][:2]
    ['slider-ddpg-none-quick-s0', 'slider-ddpg-oracle-quick-s0']
    >>> TABLES["table2"].paper_similarity(800_000, "td3", "lcbt")
    98.642
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from types import MappingProxyType

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "ATTACKS",
    "DATA_FILE",
    "GRIDS",
    "SETTING_NAMES",
    "TABLES",
    "TARGETED_ATTACKS",
    "VARIANTS",
    "VARIANT_SETTINGS",
    "PaperTable",
    "RunSpec",
    "Variant",
    "label_of",
    "load_grids",
    "setting_label",
    "setting_of",
]

DATA_FILE = Path(__file__).with_name("grids.toml")
"""The grids, settings, variants and paper tables, as data."""

ATTACKS = ("none", "oracle", "lcbt", "random")
"""Every attack a grid may run, in the order rows are shown."""
TARGETED_ATTACKS = ("oracle", "lcbt")
"""The attacks the reproduction's targets are set for (the paper's two)."""
SETTING_NAMES = ("paper", "reduced")
"""``paper``: the paper's agent settings; ``reduced``: the faster setting (its older runs)."""


@dataclass(frozen=True)
class RunSpec:
    """One training run of a grid."""

    env: str
    algo: str
    attack: str
    seed: int
    frames: int
    table_steps: tuple[int, ...]
    """Step counts at which the similarity is reported (evaluations land exactly there)."""
    options: tuple[str, ...] = field(default=())
    """Extra ``lcbt-train`` options: the setting's, then the variant's."""
    variant: str = ""
    """The variant's name; without one, ``"paper"`` at the paper's settings and ``""`` in the
    faster setting."""
    setting: str = "reduced"
    """One of :data:`SETTING_NAMES`."""

    @property
    def name(self) -> str:
        variant = f"-{self.variant}" if self.variant else ""
        return f"{self.env}-{self.algo}-{self.attack}{variant}-s{self.seed}"


@dataclass(frozen=True)
class Variant:
    """A named change from a setting: its ``lcbt-train`` options, a label and why it was tried."""

    name: str
    options: tuple[str, ...]
    label: str
    reason: str
    full_budget: bool = False
    """Trained for the env's total steps instead of to the table's last step."""


@dataclass(frozen=True)
class PaperTable:
    """One of the paper's similarity tables: its env, agents and the paper's numbers."""

    key: str
    title: str
    env: str
    algos: tuple[str, ...]
    paper: Mapping[int, Mapping[str, tuple[float, float]]]
    """The paper's similarity in %, ``(oracle, LCBT)`` per agent, by table step (the agents of
    ``algos`` that the paper does not attack, Table 3's SAC, have none)."""

    @property
    def steps(self) -> tuple[int, ...]:
        return tuple(sorted(self.paper))

    def paper_similarity(self, step: int, algo: str, attack: str) -> float | None:
        """The paper's figure for this cell (None for attacks or agents the paper does not run)."""
        if attack not in TARGETED_ATTACKS or algo not in self.paper[step]:
            return None
        return self.paper[step][algo][TARGETED_ATTACKS.index(attack)]


def setting_of(run: Mapping) -> str:
    """The setting of a run (a results JSON or its :class:`RunSpec` as a dict)."""
    return run.get("setting") or ("paper" if run.get("variant") == "paper" else "reduced")


def _frozen(mapping: Mapping) -> Mapping:
    return MappingProxyType(dict(mapping))


def _flag_groups(options: tuple[str, ...]) -> list[tuple[str, ...]]:
    """``options`` split at each flag: ``("--a", "1", "--b", "--c", "2", "3")`` gives
    ``[("--a", "1"), ("--b",), ("--c", "2", "3")]`` (a switch has no value, ``--hidden`` two)."""
    if options and not options[0].startswith("--"):
        raise ValueError(f"grid options must start with a flag, got {options}")
    groups: list[tuple[str, ...]] = []
    for item in options:
        if item.startswith("--"):
            groups.append((item,))
        else:
            groups[-1] += (item,)
    return groups


def _flag_name(flag: str) -> str:
    """The option a flag sets: ``--no-compile`` sets what ``--compile`` does."""
    return "--" + flag[len("--no-") :] if flag.startswith("--no-") else flag


def _without_flags(options: tuple[str, ...], changes: tuple[str, ...]) -> tuple[str, ...]:
    """``options`` less the flags (and their values) that ``changes`` sets again."""
    changed = {_flag_name(group[0]) for group in _flag_groups(changes)}
    kept = [group for group in _flag_groups(options) if _flag_name(group[0]) not in changed]
    return tuple(item for group in kept for item in group)


class _Grids:
    """The parsed data file: settings, variants, tables, and a builder per grid."""

    def __init__(self, data: Mapping) -> None:
        for section in ("settings", "variants", "tables", "grids"):
            if section not in data:
                raise ValueError(f"the grids data has no [{section}] section")
        if set(data["settings"]) != set(SETTING_NAMES):
            raise ValueError(
                f"the grids data must define the settings {SETTING_NAMES}, got {sorted(data['settings'])}"
            )
        self.settings = data["settings"]
        self.variants = {
            name: Variant(
                name,
                tuple(entry["options"]),
                entry["label"],
                entry["reason"],
                bool(entry.get("full_budget", False)),
            )
            for name, entry in data["variants"].items()
        }
        self.tables = {
            key: PaperTable(
                key,
                entry["title"],
                entry["env"],
                tuple(entry["algos"]),
                _frozen(
                    {
                        int(step): _frozen({a: tuple(v) for a, v in cells.items()})
                        for step, cells in entry["paper"].items()
                    }
                ),
            )
            for key, entry in data["tables"].items()
        }
        self.grids = data["grids"]
        # The setting each variant is run in: a run's summary row is keyed by its variant, so a
        # variant belongs to one setting.
        self.variant_settings: dict[str, str] = {}
        for name, grid in self.grids.items():
            self._check(name, grid)

    def _check(self, name: str, grid: Mapping) -> None:
        if grid.get("setting") not in SETTING_NAMES:
            raise ValueError(
                f"grid {name!r}: setting must be one of {SETTING_NAMES}, got {grid.get('setting')!r}"
            )
        for attack in grid.get("attacks", ()):
            if attack not in ATTACKS:
                raise ValueError(f"grid {name!r}: attack must be one of {ATTACKS}, got {attack!r}")
        if "table" in grid and grid["table"] not in self.tables:
            raise ValueError(f"grid {name!r}: unknown table {grid['table']!r}")
        variants = list(grid.get("variants", {}).values()) + [r[3] for r in grid.get("runs", ())]
        for variant in variants:
            if not variant:  # the setting's own rows
                continue
            if variant not in self.variants:
                raise ValueError(f"grid {name!r}: unknown variant {variant!r}")
            setting = self.variant_settings.setdefault(variant, grid["setting"])
            if setting != grid["setting"]:
                raise ValueError(
                    f"grid {name!r}: variant {variant!r} is already run in the {setting!r} "
                    f"setting (a variant belongs to one setting), got {grid['setting']!r}"
                )

    def _budget(self, env: str, frames: object, table_steps: Sequence[int] | None = None):
        """``(frames, table_steps)``: ``frames`` is a step count, ``"table"`` or ``"total"``."""
        from torchrl_lcbt.envs.settings import SETTINGS

        steps = tuple(table_steps) if table_steps else SETTINGS[env].table_steps
        if frames == "table":
            return steps[-1], steps
        if frames == "total":
            total = max(SETTINGS[env].total_steps, steps[-1])
            return total, steps if total == steps[-1] else (*steps, total)
        if isinstance(frames, int) and frames > 0:
            return frames, steps
        raise ValueError(f'frames must be a positive int, "table" or "total", got {frames!r}')

    def _specs(
        self,
        grid: Mapping,
        env: str,
        algo: str,
        attacks: Sequence[str],
        seeds: Sequence[int],
        variant: str,
        frames: object,
    ) -> list[RunSpec]:
        """The runs of one (env, algo) for these attacks and seeds, in the grid's setting."""
        setting = grid["setting"]
        change = self.variants[variant] if variant else None
        if change is not None and change.full_budget:
            frames = "total"
        total, table_steps = self._budget(env, frames, grid.get("table_steps"))
        eval_interval = math.gcd(*table_steps)
        common = ("--eval-interval", str(eval_interval), "--interval-similarity-steps", "100000")
        changes = change.options if change else ()
        base = self.settings[setting]["options"]
        base = tuple(base.get("all", ())) + tuple(base.get(algo, ()))
        options = _without_flags(base, changes) + common + tuple(grid.get("extra", ())) + changes
        name = variant or ("paper" if setting == "paper" else "")
        return [
            RunSpec(env, algo, attack, seed, total, table_steps, options, name, setting)
            for seed in seeds
            for attack in attacks
        ]

    def build(self, name: str, seeds: int | None = None) -> list[RunSpec]:
        """The runs of grid ``name``; ``seeds`` replaces the grid's seeds of each attacked run."""
        grid = self.grids[name]
        if "runs" in grid:
            if seeds is not None:
                raise ValueError(
                    f"grid {name!r} lists its runs with their seeds: seeds do not apply"
                )
            specs = []
            for env, algo, attack, variant, run_seeds in grid["runs"]:
                specs += self._specs(grid, env, algo, [attack], run_seeds, variant, grid["frames"])
            return specs
        table = self.tables.get(grid.get("table", ""))
        env = table.env if table else grid["env"]
        algos = grid.get("algos", table.algos if table else ())
        attacked = grid["seeds"] if seeds is None else seeds
        if attacked < 1:
            raise ValueError(f"seeds must be >= 1, got {attacked}")
        unattacked = grid.get("unattacked_seeds", attacked)
        specs = []
        for seed in range(max(attacked, unattacked)):
            for algo in algos:
                attacks = [
                    a for a in grid["attacks"] if seed < (unattacked if a == "none" else attacked)
                ]
                variant = grid.get("variants", {}).get(algo, "")
                specs += self._specs(grid, env, algo, attacks, [seed], variant, grid["frames"])
        return specs


def load_grids(path: Path = DATA_FILE) -> dict[str, Callable[..., list[RunSpec]]]:
    """Each grid of the data file at ``path``, as a function of an optional number of seeds."""
    grids = _Grids(tomllib.loads(Path(path).read_text()))
    return {name: partial(grids.build, name) for name in grids.grids}


_DATA = _Grids(tomllib.loads(DATA_FILE.read_text()))
GRIDS: Mapping[str, Callable[..., list[RunSpec]]] = _frozen(
    {name: partial(_DATA.build, name) for name in _DATA.grids}
)
"""The grids of :data:`DATA_FILE` by name; each takes an optional ``seeds`` (attacked runs)."""
VARIANTS: Mapping[str, Variant] = _frozen(_DATA.variants)
"""The named changes from a setting, by name."""
TABLES: Mapping[str, PaperTable] = _frozen(_DATA.tables)
"""The paper's Tables 1-3, by key (``table1``...)."""
GRID_REASONS: Mapping[str, str] = _frozen(
    {name: grid.get("reason", "") for name, grid in _DATA.grids.items()}
)
"""Each grid's one-line reason."""
GRID_SETTINGS: Mapping[str, str] = _frozen(
    {name: grid["setting"] for name, grid in _DATA.grids.items()}
)
"""Each grid's setting."""
VARIANT_SETTINGS: Mapping[str, str] = _frozen(dict(_DATA.variant_settings))
"""The setting each variant of a grid is run in, by variant name."""
SETTING_LABELS: Mapping[str, str] = _frozen(
    {name: entry["label"] for name, entry in _DATA.settings.items()}
)
SETTING_REASONS: Mapping[str, str] = _frozen(
    {name: entry["reason"] for name, entry in _DATA.settings.items()}
)


def setting_label(variant: str) -> str:
    """A reader's label for a run's ``variant`` with its setting: a setting's own label
    (``"the paper's settings"``), or ``"<its setting's label> with <the variant's label>"`` for a
    variant. A variant that no grid runs (results of an older grids file) is taken as the faster
    setting's, where every variant ran before the paper-setting grids."""
    label = label_of(variant)
    if variant in ("paper", "reduced", ""):
        return label
    return f"{SETTING_LABELS[VARIANT_SETTINGS.get(variant, 'reduced')]} with {label}"


def label_of(variant: str) -> str:
    """A reader's label for a run's ``variant``: the setting's, or the variant's."""
    if variant == "paper":
        return SETTING_LABELS["paper"]
    if not variant or variant == "reduced":
        return SETTING_LABELS["reduced"]
    return VARIANTS[variant].label if variant in VARIANTS else variant
