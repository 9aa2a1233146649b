"""The documentation: the API reference is built from the docstrings, the README's and the docs pages'
results tables from benches/results; neither may go stale."""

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


def test_the_docs_pages_tables_are_rendered_from_their_results_files():
    builder = _builder("build_readme")
    assert builder.PAGES
    for page in builder.PAGES:
        committed = (ROOT / page).read_text()
        assert builder.build(committed, page=page) == committed, f"{page} is stale: run `python docs/build_readme.py`"


def test_every_renderer_has_one_page_and_every_page_of_docs_is_checked():
    builder = _builder("build_readme")
    placed = [key for renderers in builder.PAGES.values() for key in renderers]
    assert sorted(placed) == sorted(set(placed)), "a table is on two pages"
    pages = {f"docs/{p.name}" for p in (ROOT / "docs").glob("*.md")} - {"docs/api.md"}  # api.md: build_api
    assert pages == set(builder.PAGES), sorted(pages ^ set(builder.PAGES))


def test_the_docs_hold_no_issue_numbers_commit_hashes_or_machine_asides():
    """The README and docs are for a stranger: no tracker history, no revisions (a results file
    keeps its revision), no "this VM"; a measurement names its machine from its results file."""
    texts = {"README.md": (ROOT / "README.md").read_text()}
    texts |= {f"docs/{p.name}": p.read_text() for p in (ROOT / "docs").glob("*.md")}
    for name, text in texts.items():
        for pattern in (r"\bissues? \d+", r"\b(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}\b", r"\bthis VM\b",
                        r"\bsession\b", r"\bstop \d+\b"):  # fmt: skip
            found = re.findall(pattern, text, flags=re.IGNORECASE)
            assert not found, (name, pattern, found[:5])


def _anchors(text: str) -> set[str]:
    """GitHub's anchors of a markdown page's headings (outside code blocks)."""
    out, code = set(), False
    for line in text.splitlines():
        code ^= line.startswith("```")
        if not code and re.match(r"#{1,6} ", line):
            title = line.lstrip("#").strip().lower()
            out.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return out


def test_every_relative_link_of_the_docs_resolves():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    broken = []
    for page in pages:
        text = page.read_text()
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            path, _, anchor = target.partition("#")
            file = (page.parent / path).resolve() if path else page
            if not file.exists():
                broken.append(f"{page.name}: {target} (no file)")
            elif anchor and file.suffix == ".md" and anchor not in _anchors(file.read_text()):
                broken.append(f"{page.name}: {target} (no heading)")
    assert not broken, broken


def test_the_open_loop_renderer_has_the_readme_table_s_layout():
    """The open-loop table's renderer on ``faster openloop --json`` results built from the
    page's own numbers gives the page's table: the same header, rows and cells, the ratios within the
    rounding of the shown values (a check of the renderer apart from the committed files)."""
    builder = _builder("build_readme")
    lines = (ROOT / "docs" / "policies.md").read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| action index |"))
    shown = lines[start : start + 2 + 3 * len(builder.TASKS)]
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in shown]
    indices = [int(c) for c in cells[0][1:-1]]
    results = {}
    for task in builder.TASKS:
        rows = {label.split(": ", 1)[1]: values for label, *values in cells[2:] if label.startswith(f"{task}: ")}
        result = {"chunks": 200, "horizon": 30}
        for schedule, label in (("has", "HAS"), ("constant", "constant")):
            mae = [0.5] * 30  # the indices the table leaves out must not matter
            for i, v in zip(indices, rows[label]):
                mae[i] = float(v)
            result[schedule] = {"mae": mae, "sem": [0.0] * 30, "mean": float(rows[label][-1])}
        results[task] = result
    rendered = builder.openloop_table(results).splitlines()
    assert len(rendered) == len(shown)
    for got, want in zip(rendered, shown):
        got_cells = [c.strip() for c in got.strip("|").split("|")]
        want_cells = [c.strip() for c in want.strip("|").split("|")]
        assert got_cells[0] == want_cells[0] and len(got_cells) == len(want_cells), (got, want)
        if want_cells[0].endswith("HAS / constant"):  # from 4-decimal values: within their rounding
            assert all(abs(float(g) - float(w)) <= 0.025 for g, w in zip(got_cells[1:], want_cells[1:])), (got, want)
        else:
            assert got == want


def test_the_math_cites_the_paper():
    import faster
    from faster.policy import sampler
    from faster.runtime import analysis
    from faster.training import train

    for obj in (
        faster.HorizonAwareSchedule,
        faster.HorizonAwareSchedule.hit_times,
        faster.HorizonAwareSchedule.timestep_table,
        faster.HorizonAwareSchedule.training_timesteps,
        sampler,
        train,
        analysis,
    ):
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

    for mod, names in (
        (
            faster,
            [
                "HorizonAwareSchedule",
                "StreamingSampler",
                "ConstantSchedule",
                "RTCSampler",
                "NonFiniteError",
                "load_policy",
                "FlowPolicy",
            ],
        ),
        (faster.runtime.client, ["ClientConfig", "RobotClient"]),
        (faster.runtime.delay, ["DelayEstimatorConfig"]),
        (faster.runtime.plan, ["plan_mode"]),
        (faster.runtime.latency, ["LatencyProfile"]),
        (faster.serving.server, ["PolicyServer"]),
        (faster.runtime.wall_clock, ["pace"]),
        (faster.serving.ws_client, ["WebsocketBackend"]),
    ):
        for name in names:
            assert name in guide and hasattr(mod, name), name
    for attr in ("delay", "execution_horizon", "ttfa", "expected_reaction"):
        assert f"plan.{attr}" in guide
        assert hasattr(faster.runtime.plan.ModePlan, attr) or attr in faster.runtime.plan.ModePlan.__dataclass_fields__


def test_inline_values_render_from_the_results_and_unknown_keys_are_refused():
    import pytest

    builder = _builder("build_readme")
    text = "a <!-- value: train_minutes:6000 -->?<!-- /value --> b"
    built = builder.build(text + "\n" + "\n".join(f"<!-- table: {k} -->\n<!-- /table -->" for k in builder.TABLES))
    ((key, shown),) = builder.values(built)
    assert key == "train_minutes:6000" and float(shown) == round(6000 * builder._train_s_per_step() / 60)
    with pytest.raises(ValueError, match="unknown key 'nope'"):
        builder.build(
            "<!-- value: nope -->1<!-- /value -->\n"
            + "\n".join(f"<!-- table: {k} -->\n<!-- /table -->" for k in builder.TABLES)
        )
