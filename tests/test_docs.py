"""The documentation: the API reference is built from the docstrings, the README's results tables
from benches/results; neither may go stale."""

import importlib.util
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _builder(name: str = "build_api"):
    spec = importlib.util.spec_from_file_location(name, ROOT / "docs" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_api_reference_is_current_and_every_public_name_has_a_docstring():
    built = _builder().build()
    assert "(no docstring)" not in built, [line for line in built.splitlines() if "(no docstring)" in line][:5]
    committed = (ROOT / "docs" / "api.md").read_text()
    assert built == committed, "docs/api.md is stale: run `make docs`"


def test_the_readme_tables_are_rendered_from_their_results_files():
    builder = _builder("build_readme")
    committed = (ROOT / "README.md").read_text()
    built = builder.build(committed)  # also fails on a marker without a renderer, or a renderer without a marker
    now, shown = builder.regions(built), builder.regions(committed)
    stale = [key for key in shown if now[key] != shown[key]]
    assert not stale and built == committed, f"README.md is stale ({stale}): run `python docs/build_readme.py`"


def test_the_math_cites_the_paper():
    import faster
    from faster.policy import sampler
    from faster.runtime import analysis
    from faster.training import train

    for obj in (faster.HorizonAwareSchedule, faster.HorizonAwareSchedule.hit_times,
                faster.HorizonAwareSchedule.timestep_table, faster.HorizonAwareSchedule.training_timesteps,
                sampler, train, analysis):
        doc = obj.__doc__ or ""
        assert re.search(r"\b(eq\.|Alg\.|Section|Table|Appendix)", doc), obj


def test_the_guide_names_only_what_exists():
    guide = (ROOT / "docs" / "guide.md").read_text()
    import faster.runtime.client
    import faster.runtime.delay
    import faster.runtime.latency
    import faster.runtime.plan
    import faster.runtime.wall_clock
    import faster.serving.server
    import faster.serving.ws_client

    for mod, names in ((faster, ["HorizonAwareSchedule", "StreamingSampler", "ConstantSchedule", "RTCSampler",
                                 "NonFiniteError", "load_policy"]),
                       (faster.runtime.client, ["ClientConfig", "RobotClient"]),
                       (faster.runtime.delay, ["DelayEstimatorConfig"]), (faster.runtime.plan, ["plan_mode"]),
                       (faster.runtime.latency, ["LatencyProfile"]), (faster.serving.server, ["PolicyServer"]),
                       (faster.runtime.wall_clock, ["pace"]), (faster.serving.ws_client, ["WebsocketBackend"])):
        for name in names:
            assert name in guide and hasattr(mod, name), name
    for attr in ("delay", "execution_horizon", "ttfa", "expected_reaction"):
        assert f"plan.{attr}" in guide
        assert hasattr(faster.runtime.plan.ModePlan, attr) or attr in faster.runtime.plan.ModePlan.__dataclass_fields__
