"""The one config object: paper defaults, YAML, errors naming the key."""

import pytest

from planner.config import PlannerConfig, load_config
from planner.errors import ConfigError, PlannerError


def test_defaults_are_the_papers():
    cfg = PlannerConfig()
    assert (cfg.n_uavs, cfg.population_size, cfg.generations, cfg.horizon_steps, cfg.view_radius_cells) == (
        4,
        100,
        100,
        7,
        1,
    )
    assert (cfg.mutation_factor, cfg.crossover_rate, cfg.w1, cfg.w2, cfg.w3, cfg.w4) == (0.5, 0.1, 0.6, 0.4, 1.0, 0.0)
    assert cfg.stages == 100 and not cfg.crossover_forced_gene and cfg.flyable_margin_cells == 7


@pytest.mark.parametrize(
    "key, value",
    [
        ("population_size", 3),
        ("horizon_steps", 0),
        ("crossover_rate", 0.0),
        ("crossover_rate", 1.5),
        ("mutation_factor", 0.0),
        ("mutation_factor", 2.0),
        ("n_uavs", 0),
        ("w2", -1.0),
        ("optimizer", "pso"),
        ("fitness", "greedy"),
        ("stages", 0),
        ("view_radius_cells", -1),
        ("seed", -1),
        ("margin_cells", -2),
        ("n_uavs", "four"),
        ("crossover_forced_gene", 1),
        ("population_size", 10.5),
    ],
)
def test_invalid_values_name_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        PlannerConfig(**{key: value})


def test_exact_optimiser_refuses_horizons_beyond_its_tables():
    with pytest.raises(ConfigError, match="horizon_steps.*optimizer: de"):
        PlannerConfig(horizon_steps=11)
    assert PlannerConfig(horizon_steps=11, optimizer="de").horizon_steps == 11


def test_yaml_file_and_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("horizon_steps: 5\ncrossover_rate: 0.3\nseed: 4\n")
    cfg = load_config(path, seed=9, stages=None)
    assert (cfg.horizon_steps, cfg.crossover_rate, cfg.seed, cfg.stages) == (5, 0.3, 9, 100)
    assert isinstance(load_config(None, mutation_factor=1).mutation_factor, float)


@pytest.mark.parametrize(
    "text, message",
    [
        ("horizon: 5\n", "unknown config key 'horizon'"),
        ("- 1\n- 2\n", "expected a mapping"),
        ("a: [1,\n", "not valid YAML"),
        ("population_size: 2\n", "population_size"),
    ],
)
def test_bad_config_files(tmp_path, text, message):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(path)


def test_missing_config_file_is_a_planner_error(tmp_path):
    with pytest.raises(PlannerError, match="cannot read"):
        load_config(tmp_path / "nope.yaml")


def test_config_errors_are_value_errors_too():
    with pytest.raises(ValueError):
        PlannerConfig(crossover_rate=3.0)


def test_serve_lifts_the_vehicles_wall_rate_cap_only_when_its_positions_need_it():
    from decsmu_base.flight import MAX_TELEMETRY_WALL_HZ
    from decsmu_base.georef import Georef
    from planner.serve.daemon import resolve_speedup
    from planner.serve.fleet import sim_vehicle_args

    georef = Georef(21.5, -158.0, 200.0, 120.0)
    cfg = PlannerConfig()
    speedup = resolve_speedup(cfg, georef.cell_size_m)  # 160: 5 positions per cell = 100/s of wall time
    args = sim_vehicle_args(cfg, georef, speedup)
    wall_hz = float(args[args.index("--position-rate-hz") + 1]) * speedup
    assert wall_hz == pytest.approx(MAX_TELEMETRY_WALL_HZ)
    if "--max-wall-rate-hz" in args:  # at most a rounding above the default
        assert float(args[args.index("--max-wall-rate-hz") + 1]) == pytest.approx(MAX_TELEMETRY_WALL_HZ)
    denser = cfg.replace(positions_per_cell=10.0)
    args = sim_vehicle_args(denser, georef, speedup)
    assert float(args[args.index("--max-wall-rate-hz") + 1]) == pytest.approx(200.0)
    assert "--max-wall-rate-hz" not in sim_vehicle_args(denser, georef)  # no speed-up given: nothing to lift
