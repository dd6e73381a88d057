"""A laboratory's runs on the simulated bench in lock-step, as a certificate needs them: a
configuration with a site survey, then as found, calibration and as left."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bench.app.bench_factory import open_bench, sim_operator
from bench.app.runner import execute_on
from bench.config import load_config
from bench.store import Store
from procedures import get_procedure

SURVEY_U = {"field_u_nT": 10.0, "dip_u_deg": 0.01, "declination_u_deg": 0.03}


def write_config(folder: Path) -> Path:
    """A site survey equal to the simulated Earth's field, with a stated uncertainty."""
    ref = load_config(None).reference_field()
    path = folder / "bench.toml"
    path.write_text(
        f'[store]\npath = "{folder / "store.sqlite"}"\n'
        f'[reference]\nsource = "survey"\nfield_uT = {ref.total_uT!r}\n'
        f"dip_deg = {ref.dip_deg!r}\ndeclination_deg = {ref.declination_deg!r}\n"
        + "".join(f"{k} = {v}\n" for k, v in SURVEY_U.items())
        + '[laboratory]\nname = "Test calibration lab"\naddress = "1 Bench Road, Testtown"\n'
          'accreditation_id = "CNAS L0000"\ncertificate_prefix = "TCL"\n'
          '[traceability]\nencoders = "encoders, certificate ENC-7"\nencoder_u_deg = 0.01\n')
    return path


# A short multi-position plan (3 revolutions at 120°/s: 4 CPU-s instead of 27 for the
# default 8 at 30°/s) still calibrates the simulated sub well enough for every as-left check
# to pass; the as-left verification at its 3 default tilts, 2 azimuths (24 checks); the
# as-found one needs only to fail somewhere.  (The default attitudes: test_procedures.py.)
SHORT_CALIBRATION = ["tilts_deg=0,90", "reclamp_rolls_deg=90", "reclamp_tilts_deg=45",
                     "rate_deg_s=120"]


def lab_runs(config_path: Path, sealer: Any = None) -> dict[str, str]:
    """As found, calibration, as left on the simulated bench in lock-step (operator
    ``tester``), sealed by ``sealer`` if given; their uids by name."""
    config = load_config(config_path)
    runs = {}
    with Store.open(config.store.path) as store, \
            open_bench(config, sim=True, lockstep=True) as bench:
        for name, procedure, sets in [
                ("as_found", "verification", ["calibration=none", "samples_per_station=5",
                                              "tilts_deg=60", "azimuths_deg=0,180"]),
                ("calibration", "multi-position", SHORT_CALIBRATION),
                ("as_left", "verification", ["samples_per_station=5", "azimuths_deg=0,180"])]:
            proc = get_procedure(procedure)
            summary = execute_on(bench, proc, proc.resolve(sets), store,
                                 config.reference_field(), sim_operator(bench.sim), "tester",
                                 lambda m, f: None, sealer=sealer)
            assert summary.status == "finished", summary.outcome
            runs[name] = summary.run.uid
    return runs
