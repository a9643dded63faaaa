"""The served API against openapi.yaml: schemathesis with every check, in every phase (examples, coverage,
fuzzing, stateful), on the real app with objects registered — what ``st run openapi.yaml --checks all`` does,
run in-process and seeded, so the same cases are made on every run.

This drives schemathesis's engine (the one behind ``st run``) rather than ``schema.parametrize()``: one run
over all operations is what the issue measured, it includes the coverage phase's probes (unexpected
methods, missing headers, malformed bodies) and the stateful phase over the document's links, and it
counts the cases it makes.
"""

from __future__ import annotations

import time
import tomllib
from collections import Counter

import pytest
import schemathesis
from schemathesis.engine import Status, StopReason, events, from_schema
from schemathesis.engine.statistic import Statistic
from schemathesis.python import asgi as schemathesis_asgi
from service_helpers import ADMIN_TOKEN, box_ply, cylinder_ply, make_settings, register, wait_status

from service.app import create_app
from service.config import REPO_ROOT

SEED = 20261217
MAX_EXAMPLES = 180  # per operation and phase; about 2,400 cases in all with 4.32.5
MIN_CASES = 2000

# The repository's schemathesis settings (the 422s JSON Schema cannot state, deleting only in the stateful phase),
# as `schemathesis run` reads them; the run here adds its seed and volume.
CONFIG_FILE = REPO_ROOT / "schemathesis.toml"


@pytest.fixture
def app_with_objects(tmp_path):
    """The real app (default model) with a box and a cylinder registered and ready. Its lifespan runs on
    schemathesis's event loop, where schemathesis's ASGI transport sends every request."""
    # 16 templates per object (upper-0, no in-plane copies) is the smallest set, and the most a request may
    # ask for: a generated mesh that happens to parse builds quickly.
    app = create_app(make_settings(tmp_path / "data", max_templates_per_object=16))
    try:
        with schemathesis_asgi.get_client(app) as client:
            assert app.state.runtime.wait_ready(timeout=60)
            created = [register(client, box_ply(), "box"), register(client, cylinder_ply(), "cylinder")]
            for object_ in created:
                assert wait_status(client, object_["id"])["status"] == "ready"
        yield app
    finally:
        schemathesis_asgi.shutdown_lifespans()


def _config() -> schemathesis.Config:
    settings = tomllib.loads(CONFIG_FILE.read_text().replace("${POSEBANK_ADMIN_TOKEN}", ADMIN_TOKEN))
    settings.update(seed=SEED, generation={"max-examples": MAX_EXAMPLES, "deterministic": True, "database": "none"})
    config = schemathesis.Config.from_dict(settings)
    config.projects.override.checks.update(included_check_names=["all"])  # --checks all
    return config


def test_served_api_conforms_to_openapi_yaml(app_with_objects):
    config = _config()
    schema = schemathesis.openapi.from_path(REPO_ROOT / "openapi.yaml", config=config)
    schema.app = app_with_objects

    statistic = Statistic()
    errors: list[events.NonFatalError] = []
    phases: dict[str, Status] = {}
    stateful_transitions = 0
    cases_by_phase: Counter[str] = Counter()
    finished: events.EngineFinished | None = None
    started = time.perf_counter()
    for event in from_schema(schema).execute():
        if isinstance(event, events.ScenarioFinished):
            statistic.on_scenario_finished(event.recorder)
            cases_by_phase[event.phase.value] += len(event.recorder.cases)
        elif isinstance(event, events.NonFatalError):
            errors.append(event)
        elif isinstance(event, events.FatalError):
            raise event.exception
        elif isinstance(event, events.PhaseStarted) and isinstance(event.payload, events.StatefulPhasePayload):
            stateful_transitions = event.payload.transitions_selected
        elif isinstance(event, events.PhaseFinished):
            phases[event.phase.name.value] = event.status
        elif isinstance(event, events.EngineFinished):
            finished = event
    elapsed = time.perf_counter() - started
    print(f"schemathesis: {statistic.total_cases} cases in {elapsed:.0f} s ({dict(cases_by_phase)}), "
          f"{stateful_transitions} links")

    output = config.projects.get_default().output
    assert not errors, "\n\n".join(f"{e.label}: {e.info.format(bold=str, base_url_is_set=False)}" for e in errors)
    reports = [f"{label}\n{group.format(index=None, curl=group.code_sample, config=output)}"
               for label, groups in statistic.failures.items() for group in groups.values()]
    assert not reports, f"{len(reports)} failing case(s):\n\n" + "\n\n".join(reports)
    assert finished is not None and finished.stop_reason == StopReason.COMPLETED
    assert not finished.failures, finished.failures  # run-level checks
    assert statistic.errored_cases == 0
    # Every phase ran, the stateful one over the document's links included.
    for phase in ("examples", "coverage", "fuzzing", "stateful"):
        assert phases.get(phase) == Status.SUCCESS, phases
        assert cases_by_phase[phase] > 0, cases_by_phase
    assert stateful_transitions >= 5  # POST /objects links to three operations, GET /objects to two (no delete)
    assert statistic.total_cases >= MIN_CASES
