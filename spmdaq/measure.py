"""`spmdaq measure`: the broadband measurement end to end, with a run record and a summary.

Used by the CLI and the console; the sequence itself is the plan in
`spmdaq.plans.broadband`, carried out by `spmdaq.plans.runner`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from spmdaq.measure_config import load_measure_config
from spmdaq.plans.broadband import MeasurementResult, broadband_measurement
from spmdaq.plans.runner import PlanRunner
from spmdaq.protocol import Limits


@dataclass
class MeasureOptions:
    device: str | None = None
    config: str | None = None
    out: str = "run.h5"
    json: str | None = None
    seed: int | None = None
    max_iterations: int | None = None
    target_error: float | None = None
    overwrite: bool = True
    resume: str | None = None  # an incomplete run record to continue


def build_config(opts: MeasureOptions) -> tuple[dict, dict]:
    cfg, emulator = load_measure_config(opts.config)
    if opts.seed is not None:
        cfg["measure"]["seed"] = opts.seed
    if opts.max_iterations is not None:
        cfg["miic"]["max_iterations"] = opts.max_iterations
    if opts.target_error is not None:
        cfg["miic"]["target_error"] = opts.target_error
    return cfg, emulator


def open_device(opts: MeasureOptions, cfg: dict, emulator: dict, explicit_keys: set[str]):
    """The target: the given URL, or the embedded emulator configured by the file's tables."""
    import spmdaq

    if opts.device:
        return spmdaq.open(opts.device), None
    from firmware_sim import parse_config

    emu_config = parse_config(emulator)
    emu_config = emu_config.replace(**{"noise.seed": cfg["measure"]["seed"]})
    # On the embedded emulator the instrument facts the operator would know (z-sensor
    # calibration, tip radius, sample Poisson ratio) follow the emulator's configuration.
    for key, emu_key in (("calibration.z_sensor_nm_per_volt", "piezo.z_sensor_nm_per_volt"),
                         ("analysis.tip_radius", "cantilever.tip_radius"),
                         ("analysis.poisson", "samples.pdms.poisson"),
                         ("calibration.temperature", "cantilever.temperature")):
        if key not in explicit_keys:
            table, name = key.split(".")
            cfg[table][name] = emu_config[emu_key]
    return spmdaq.open("emu://", config=emu_config, clock="freerun"), emu_config


def _explicit_keys(path: str | None) -> set[str]:
    if path is None:
        return set()
    import tomllib

    tables = tomllib.loads(Path(path).read_text())
    return {f"{t}.{k}" for t, v in tables.items() if isinstance(v, dict) for k in v}


def summary(result: MeasurementResult, record_path: str | None) -> dict[str, Any]:
    """The JSON summary (`--json`): MIIC history, calibration, record path."""
    trials = [{"rms_error": s.metrics.in_band, "rms_error_full_band": s.metrics.full_band,
               "max_error": s.metrics.max_error, "dc_error": s.metrics.dc_error}
              for s in result.miic_steps]
    trials = [{k: float(t[k]) for k in ("rms_error", "rms_error_full_band", "max_error",
                                        "dc_error")} for t in result.miic_recorded] + trials
    return {
        "miic": {
            **{key: [t[key] for t in trials] for key in ("rms_error", "rms_error_full_band",
                                                         "max_error", "dc_error")},
            "iterations": len(trials),
            "converged": result.miic_verdict == "converged",
            "verdict": result.miic_verdict,
        },
        "calibration": {
            "spring_constant": result.calibration.spring_constant,
            "invols_nm_per_volt": result.calibration.invols_nm_per_volt,
            "source": result.calibration.source,
        },
        "record": str(record_path) if record_path else None,
    }


def run_measurement(opts: MeasureOptions, *, reporter: Callable[[str, Any], None] | None = None,
                    should_stop: Callable[[], bool] | None = None,
                    device=None) -> dict[str, Any]:
    """Run the whole measurement; returns the summary (also written to opts.json).

    With `device` (an open spmdaq.Device) the run uses it and leaves it open; otherwise it
    opens opts.device or the embedded emulator and closes it at the end.
    """
    from spmdaq import __version__
    from spmdaq.record import RunRecord

    resume = None
    if opts.resume:
        from firmware_sim import Config
        from spmdaq.plans.resume import resume_state
        from spmdaq.record import open_record

        with open_record(opts.resume) as reader:
            if reader.complete:
                raise ValueError(f"{opts.resume} is a complete run record: nothing to resume")
            stored = reader.config
            resume = resume_state(reader)
        cfg = stored["measurement"]
        for key, value in (("max_iterations", opts.max_iterations),
                           ("target_error", opts.target_error)):
            if value is not None:
                cfg["miic"][key] = value
        opts.out = opts.resume
        emu_config = None
        if stored.get("emulator"):
            from firmware_sim.config import parse_config

            # the faults injected into the interrupted session are not the new session's
            defaults = dict(parse_config())
            emu_config = Config({k: (defaults[k] if k.startswith("faults.") else v)
                                 for k, v in stored["emulator"].items()})
    else:
        cfg, emulator = build_config(opts)
        explicit = _explicit_keys(opts.config)
    if device is not None:
        dev, owned = device, False
        emu_config = None if resume is None else emu_config
    elif resume is not None:
        import spmdaq

        dev = (spmdaq.open(opts.device) if opts.device else
               spmdaq.open("emu://", config=emu_config, clock="freerun"))
        owned = True
    else:
        (dev, emu_config), owned = open_device(opts, cfg, emulator, explicit), True
    started = time.time()
    try:
        m = cfg["measure"]
        dev.set_limits(Limits(m["ao_min"], m["ao_max"], m["ao_slew"], m["deflection_max"]))
        info = dev.info
        device = {"url": dev.url, "model": info.model, "serial": info.serial,
                  "firmware_version": info.firmware_version,
                  "latency_samples": info.latency_samples}
        full_config = {"measurement": cfg,
                       "emulator": dict(emu_config) if emu_config is not None else None}
        if resume is not None:
            record = RunRecord.resume(opts.out, software_version=__version__)
        else:
            record = RunRecord.create(opts.out, config=full_config,
                                      seeds={"measure": m["seed"]}, device=device,
                                      software_version=__version__, overwrite=opts.overwrite)
        with record:
            runner = PlanRunner(dev, record, sample_rate=m["sample_rate"], reporter=reporter,
                                stage_timeout=cfg["approach"]["timeout"],
                                should_stop=should_stop)
            result = runner.run(broadband_measurement(cfg, resume))
            out = summary(result, opts.out)
            out["elapsed_s"] = time.time() - started
            analysis = _analyze(record, result, cfg, reporter)
            if analysis is not None:
                out.update(analysis)
            record.write_json("results", "summary", out)
            record.finalize()
    finally:
        if owned:
            dev.close()
    if opts.json:
        Path(opts.json).write_text(json.dumps(out, indent=2, default=_json_default))
    return out


def _analyze(record, result: MeasurementResult, cfg: dict, reporter) -> dict | None:
    """The viscoelastic analysis of the two captures, if the analysis layer is present."""
    try:
        from spmdaq.analysis.pipeline import analyze_result
    except ImportError:
        return None
    return analyze_result(result, cfg, record=record, reporter=reporter)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")
