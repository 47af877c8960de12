"""The one configuration object: the paper's parameters as defaults, loaded from YAML, validated.

Every key of a YAML config file must be a field of `PlannerConfig`; an unknown key or an invalid
value raises `ConfigError` naming the key. Defaults are the paper's (Sec. 5.2): NU=4, NP=100,
T=100, H=7, r=1, F=0.5, CR=0.1, w1=0.6, w2=0.4, w3=1.0, w4=0, 100 stages. The paper does not give
cd and sd; ours are documented beside their fields.
"""

from __future__ import annotations

import dataclasses
import math
import reprlib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from decsmu_base.flight import ACCEPTANCE_RADIUS_CELLS, AIRSPEED_M_S, MAX_TURN_RATE_DEG_S
from decsmu_base.limits import item_timeout_problem
from planner.errors import ConfigError

__all__ = ["EXACT_MAX_HORIZON_STEPS", "FITNESSES", "OPTIMIZERS", "PlannerConfig", "TerritoryWeights", "load_config"]

OPTIMIZERS = ("exact", "de")
FITNESSES = ("guided", "paper", "territory")
END_GAMES = ("nearest", "assign")  # the territory fitness's flat landscape
MAX_SPEEDUP = 1000.0  # sim_vehicle's own limit
MIN_SPEEDUP = 0.1
# 3^9 = 19,683 paths; beyond that the precomputed tables outgrow the memory budget, so use DE.
EXACT_MAX_HORIZON_STEPS = 9
ON_FINISH = ("loiter", "rtl", "land")


@dataclass(frozen=True)
class TerritoryWeights:
    """The constants of the territory fitness's score (planner.core.fitness.territory; the rules and
    their tuning: docs/design/territory.md), tuned by tools/tune_territory.py. Config key `territory`:
    a mapping of some of these names to values; the others keep their defaults."""

    enclosure: float = 4.5625
    turn_cost: float = 0.0335
    look_ahead: float = 0.0
    look_ahead_cells: int = 2
    look_box_cells: int = 11
    attraction: float = 2.1241
    own_territory: bool = True  # False: head for the nearest unsearched cell of anyone's (ablation)
    neighbour_weight: float = 1.0  # w on a neighbour's side of the partition; < 1 measured worse (ablation)
    end_game: str = "nearest"  # flat landscape: "nearest" cell of its territory, or "assign" fragments
    fragment_cells: int = 100  # "assign": a fragment takes one UAV per this many cells (at most all)
    speck_cells: int = 3  # end game: a fragment of at most this many cells waits while a larger one is near
    speck_radius_cells: int = 40  # "near": within this many cells (a box around the UAV; 0: the speck rule off)
    balance_iterations: int = 0  # > 0: territories balanced like DARP (whole map, this many offset steps)
    edge_ahead_cells: int = 4  # a path whose end, this many cells further along its end heading, ...
    edge_cost: float = 1.0  # ... leaves the flyable area costs this much (0: off)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            expected = type(getattr(TerritoryWeights, f.name))
            if expected is float and isinstance(value, int) and not isinstance(value, bool):
                object.__setattr__(self, f.name, value := float(value))
            if not isinstance(value, expected) or (expected is not bool and isinstance(value, bool)):
                raise ConfigError(
                    f"config key 'territory': {f.name} expected {expected.__name__}, got {_short(value)}",
                    key="territory",
                )
            if expected in (int, float) and not (math.isfinite(value) and value >= 0):
                raise ConfigError(
                    f"config key 'territory': {f.name} must be a finite number >= 0 (got {_short(value)})",
                    key="territory",
                )
        if self.end_game not in END_GAMES:
            raise ConfigError(
                f"config key 'territory': end_game must be one of {', '.join(END_GAMES)} (got {_short(self.end_game)})",
                key="territory",
            )

    @classmethod
    def from_mapping(cls, data: Any) -> "TerritoryWeights":
        if not isinstance(data, dict):
            raise ConfigError(
                f"config key 'territory': expected a mapping of weights, got {_short(data)}", key="territory"
            )
        names = {f.name for f in fields(cls)}
        unknown = sorted((k for k in data if k not in names), key=str)
        if unknown:
            raise ConfigError(f"config key 'territory': unknown weight {unknown[0]!r}", key="territory")
        return cls(**data)


@dataclass(frozen=True)
class PlannerConfig:
    """DECSMU parameters. Field names carry units where there are any (cells, steps)."""

    n_uavs: int = 4  # NU
    stages: int = 100  # planning stages of a run
    horizon_steps: int = 7  # H: moves planned (and flown) per stage
    view_radius_cells: int = 1  # r: the view window is (2r+1) x (2r+1) cells
    population_size: int = 100  # NP
    generations: int = 100  # T
    mutation_factor: float = 0.5  # F, Eq. 10
    crossover_rate: float = 0.1  # CR, Eq. 11
    crossover_forced_gene: bool = False  # standard DE's j_rand; the paper has none
    w1: float = 0.6  # coverage weight, UAV on a mission cell (Eq. 19)
    w2: float = 0.4  # straightness weight (R2), UAV on a mission cell
    w3: float = 1.0  # coverage weight, UAV outside the mission area
    w4: float = 0.0  # turning weight (R3), UAV outside the mission area
    # The paper leaves cd and sd open. cd = 20 cells keeps neighbours sharing maps without making
    # the swarm one mind; sd = 1.5 cells forbids two UAVs in the same or adjacent cells.
    comm_distance_cells: float = 20.0  # cd, Eq. 6
    safety_distance_cells: float = 1.5  # sd: planned positions closer than this are a conflict
    margin_cells: int | None = None  # flyable band around the raster; None means H cells
    multi_hop_fusion: bool = False  # relay maps through chains of neighbours (the paper: single hop)
    optimizer: str = "exact"  # "exact" (all 3^H paths) or "de" (the paper's DE/rand/1)
    fitness: str = "territory"  # "territory" (planner/core/fitness/territory.py), "guided" (paper + frontier attraction), "paper" (Eq. 19 exactly)
    seed: int = 0
    # planner serve: the simulated vehicles and the link (wall-clock seconds unless said otherwise)
    speedup: float | None = None  # simulated / wall time, a ceiling; None: one cell of flight takes 50 ms of wall time
    vehicles_per_process: int = 64  # serve's own vehicles: sim_vehicles per process (sim_vehicle --count), 1: one each
    # flight: the defaults a hand-started sim_vehicle has too (decsmu_base.flight)
    airspeed_m_s: float = AIRSPEED_M_S
    max_turn_rate_deg_s: float = MAX_TURN_RATE_DEG_S
    acceptance_radius_cells: float = ACCEPTANCE_RADIUS_CELLS  # a waypoint is reached within this fraction of a cell
    sim_rate_hz: float = 10.0  # vehicle simulation steps per simulated second
    positions_per_cell: float = 5.0  # GLOBAL_POSITION_INT samples per cell flown (coverage from telemetry)
    upload_lead_waypoints: int = 2  # upload the next stage when this many waypoints are left (at most H)
    # mission protocol, per step; None: the spec's 1.5 s scaled to the speed-up (half a cell of
    # flight, between 50 ms and 1.5 s), so a lost frame is retried before the vehicle runs out of waypoints
    upload_item_timeout_s: float | None = None
    upload_retries: int = 5
    upload_verify: bool = True  # read each mission back after its upload; a mismatch (spliced) is re-planned
    vehicle_timeout_s: float = 5.0  # a vehicle silent this long is dead
    link_loss_rate: float = 0.0  # simulated loss of each planner link's datagrams, both ways (tests a lossy radio)
    # the vehicle lifecycle (planner.serve.lifecycle): take off from the ground (arms!), or take over in the air
    takeoff: bool = False  # upload home + NAV_TAKEOFF + the first stage, arm, switch to the mission mode
    on_finish: str = "loiter"  # after the last stage: loiter (the mission's last item), rtl or land
    fence: bool | None = None  # upload the flyable area as an inclusion fence and enable it; None: with takeoff
    ready_timeout_s: float = 300.0  # wall time a vehicle may take to have a fix, be ready, be flying, come home
    territory: TerritoryWeights = field(default_factory=lambda: TerritoryWeights())  # the territory fitness's weights

    def __post_init__(self) -> None:
        def need(key: str, ok: bool, what: str) -> None:
            if not ok:
                raise ConfigError(f"config key {key!r}: {what} (got {_short(getattr(self, key))})", key=key)

        if not isinstance(self.territory, TerritoryWeights):  # from a YAML file or a log's config: some weights by name
            object.__setattr__(self, "territory", TerritoryWeights.from_mapping(self.territory))
        for f in fields(self):
            value = getattr(self, f.name)
            expected = _FIELD_TYPES[f.name]
            if f.name in ("margin_cells", "speedup", "upload_item_timeout_s", "fence") and value is None:
                continue
            if expected is float and isinstance(value, int) and not isinstance(value, bool):
                try:
                    object.__setattr__(self, f.name, float(value))
                except OverflowError:  # an integer beyond any float (YAML reads 400 digits as int)
                    raise ConfigError(
                        f"config key {f.name!r}: must be a finite number (got {_short(value)})", key=f.name
                    ) from None
                continue
            if not isinstance(value, expected) or (expected is not bool and isinstance(value, bool)):
                raise ConfigError(
                    f"config key {f.name!r}: expected {expected.__name__}, got {_short(value)}", key=f.name
                )
            if expected is float and not math.isfinite(value):
                raise ConfigError(f"config key {f.name!r}: must be a finite number (got {_short(value)})", key=f.name)
        need("n_uavs", self.n_uavs >= 1, "must be >= 1")
        need("stages", self.stages >= 1, "must be >= 1")
        need("horizon_steps", self.horizon_steps >= 1, "H must be >= 1")
        need("view_radius_cells", self.view_radius_cells >= 0, "must be >= 0")
        need("population_size", self.population_size >= 4, "NP must be >= 4 for DE/rand/1 (r1, r2, r3 distinct from n)")
        # Upper bounds keep a typo from asking for gigabytes: DE draws its T x NP x H numbers up front.
        need("horizon_steps", self.horizon_steps <= 50, "must be <= 50")
        need("view_radius_cells", self.view_radius_cells <= 50, "must be <= 50")
        need("population_size", self.population_size <= 10_000, "must be <= 10000")
        need("generations", self.generations <= 100_000, "must be <= 100000")
        need(
            "generations",
            self.generations * self.population_size * self.horizon_steps <= 50_000_000,
            f"T x NP x H = {self.generations * self.population_size * self.horizon_steps:,} draws exceed 50,000,000",
        )
        need("stages", self.stages <= 1_000_000, "must be <= 1000000")
        need("generations", self.generations >= 1, "T must be >= 1")
        need("mutation_factor", 0.0 < self.mutation_factor <= 1.0, "F must be in (0, 1]")
        need("crossover_rate", 0.0 < self.crossover_rate <= 1.0, "CR must be in (0, 1]")
        for key in ("w1", "w2", "w3", "w4"):
            need(key, getattr(self, key) >= 0.0, "weights must be >= 0")
        need("comm_distance_cells", self.comm_distance_cells >= 0.0, "must be >= 0")
        need("safety_distance_cells", self.safety_distance_cells >= 0.0, "must be >= 0")
        if self.margin_cells is not None:
            need("margin_cells", 0 <= self.margin_cells <= 1000, "must be in 0..1000")
        need("optimizer", self.optimizer in OPTIMIZERS, f"must be one of {', '.join(OPTIMIZERS)}")
        need("fitness", self.fitness in FITNESSES, f"must be one of {', '.join(FITNESSES)}")
        need("seed", self.seed >= 0, "must be >= 0")
        if self.speedup is not None:
            need(
                "speedup", MIN_SPEEDUP <= self.speedup <= MAX_SPEEDUP, f"must be in [{MIN_SPEEDUP:g}, {MAX_SPEEDUP:g}]"
            )
        need("airspeed_m_s", self.airspeed_m_s <= 400.0, "must be <= 400 (what sim_vehicle flies)")
        need("max_turn_rate_deg_s", self.max_turn_rate_deg_s <= 360.0, "must be <= 360")
        need("sim_rate_hz", 1.0 <= self.sim_rate_hz <= 1000.0, "must be in [1, 1000]")
        need("n_uavs", self.n_uavs <= 250, "must be <= 250 (one MAVLink sysid each)")
        need("vehicles_per_process", 1 <= self.vehicles_per_process <= 250, "must be in [1, 250]")
        for key in (
            "airspeed_m_s",
            "max_turn_rate_deg_s",
            "acceptance_radius_cells",
            "sim_rate_hz",
            "positions_per_cell",
            "vehicle_timeout_s",
        ):
            need(key, getattr(self, key) > 0, "must be > 0")
        if self.upload_item_timeout_s is not None:
            problem = item_timeout_problem(self.upload_item_timeout_s)
            need("upload_item_timeout_s", problem is None, problem or "")
        need("upload_lead_waypoints", self.upload_lead_waypoints >= 1, "must be >= 1")
        need("upload_retries", self.upload_retries >= 0, "must be >= 0")
        need("link_loss_rate", 0.0 <= self.link_loss_rate <= 0.5, "must be in [0, 0.5]")
        need("on_finish", self.on_finish in ON_FINISH, f"must be one of {', '.join(ON_FINISH)}")
        need("ready_timeout_s", self.ready_timeout_s > 0, "must be > 0")
        need(
            "horizon_steps",
            self.optimizer != "exact" or self.horizon_steps <= EXACT_MAX_HORIZON_STEPS,
            f"the exact optimiser enumerates 3^H paths and stops at H = {EXACT_MAX_HORIZON_STEPS}; use optimizer: de",
        )

    @property
    def fence_on(self) -> bool:
        return self.takeoff if self.fence is None else self.fence

    @property
    def flyable_margin_cells(self) -> int:
        return self.horizon_steps if self.margin_cells is None else self.margin_cells

    def replace(self, **changes: Any) -> "PlannerConfig":
        """A copy with some keys changed (validated like a file), ignoring None values."""
        unknown = sorted(set(changes) - set(_FIELD_TYPES))
        if unknown:
            raise ConfigError(f"unknown config key {unknown[0]!r}")
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_FIELD_TYPES: dict[str, type] = {
    "n_uavs": int,
    "stages": int,
    "horizon_steps": int,
    "view_radius_cells": int,
    "population_size": int,
    "generations": int,
    "mutation_factor": float,
    "crossover_rate": float,
    "crossover_forced_gene": bool,
    "w1": float,
    "w2": float,
    "w3": float,
    "w4": float,
    "comm_distance_cells": float,
    "safety_distance_cells": float,
    "margin_cells": int,
    "multi_hop_fusion": bool,
    "optimizer": str,
    "fitness": str,
    "seed": int,
    "speedup": float,
    "vehicles_per_process": int,
    "airspeed_m_s": float,
    "max_turn_rate_deg_s": float,
    "acceptance_radius_cells": float,
    "sim_rate_hz": float,
    "positions_per_cell": float,
    "upload_lead_waypoints": int,
    "upload_item_timeout_s": float,
    "upload_retries": int,
    "upload_verify": bool,
    "vehicle_timeout_s": float,
    "link_loss_rate": float,
    "takeoff": bool,
    "on_finish": str,
    "fence": bool,
    "ready_timeout_s": float,
    "territory": TerritoryWeights,
}
assert set(_FIELD_TYPES) == {f.name for f in fields(PlannerConfig)}


def _short(value: Any) -> str:
    """A value for an error message: its repr, cut to stay a readable line."""
    short = reprlib.Repr()  # keyword arguments only from Python 3.12
    short.maxstring, short.maxother, short.maxlong = 60, 60, 40
    return short.repr(value)


def load_config(path: str | Path | None, **overrides: Any) -> PlannerConfig:
    """Read a YAML config (None: defaults only) and apply command-line overrides (None = not given)."""
    data: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"config file {path}: cannot read ({exc.strerror or exc})") from None
        except UnicodeDecodeError:
            raise ConfigError(f"config file {path}: not UTF-8 text") from None
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            first = str(exc).splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ConfigError(f"config file {path}: not valid YAML ({first})") from None
        except RecursionError:  # PyYAML recurses once per nesting level: [[[[...]]]] thousands deep
            raise ConfigError(f"config file {path}: not a config (YAML nested too deeply)") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"config file {path}: expected a mapping of keys to values")
        data = loaded
    unknown = sorted((k for k in data if k not in _FIELD_TYPES), key=str)
    if unknown:
        raise ConfigError(f"unknown config key {unknown[0]!r}" + (f" in {path}" if path else ""))
    data.update({k: v for k, v in overrides.items() if v is not None})
    return PlannerConfig(**data)
