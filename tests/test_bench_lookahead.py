"""The lookahead figure: every compared filter solves the same problem (same current action)."""

from __future__ import annotations

import numpy as np

from adrctl.bench.lookahead import (
    FIGURE,
    LookaheadConfig,
    casadi_filter,
    measure,
    mpc_filter,
    station_samples,
)


def test_the_rebuilt_mpc_and_casadi_filters_give_the_lookaheads_action():
    samples = station_samples(3, seed=5)
    assert samples and all(s.layer.correct(s.t, s.x, s.a).status == "lookahead" for s in samples)
    for s in samples[::4]:
        ref = s.layer.correct(s.t, s.x, s.a).action
        np.testing.assert_allclose(mpc_filter(s), ref, atol=1e-8, rtol=0)
        np.testing.assert_allclose(casadi_filter(s)(s), ref, atol=1e-6, rtol=0)


def test_the_figure_records_times_ratios_and_agreement_at_its_tiny_size():
    record = measure(FIGURE.sizes.tiny)
    assert record["samples"] > 0
    assert set(record["median_us"]) == {"lookahead", "one_step", "mpc_qpsolvers"}
    assert all(v > 0 for v in record["median_us"].values())
    assert record["max_action_difference"]["mpc_qpsolvers"] < 1e-8
    assert record["max_action_difference"]["casadi_ipopt"] < 1e-6
    assert np.isfinite(record["lookahead_over_mpc"])
    assert isinstance(FIGURE.sizes.quick, LookaheadConfig)


def test_cli_json_stdout_is_one_object_even_when_ipopt_prints():
    """IPOPT and other C libraries write to file descriptor 1; with --json that goes to
    stderr during the run, so stdout parses as one JSON object."""
    import json
    import subprocess
    import sys

    code = "from adrctl.cli import main; raise SystemExit(main())"
    proc = subprocess.run(
        [sys.executable, "-c", code, "bench", "--tiny", "--only", "lookahead", "--json"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert list(out["figures"]) == ["lookahead"]
