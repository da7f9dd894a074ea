"""Nothing a user types loses a record; every CLI error is one line and a non-zero exit
(issue 13). Most commands run in-process through `spmdaq.cli.main(argv)`; the ones that
need a process boundary (permissions, concurrency, a full stdout) run `python -m spmdaq`."""

from __future__ import annotations

import contextlib
import hashlib
import io
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import SHORT
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from spmdaq.cli import main
from spmdaq.record import RunRecord, open_record

DEAD = "tcp://127.0.0.1:1"  # nothing listens on port 1


def make_record(path: Path, finalize: bool = True) -> None:
    """A complete (or incomplete) run record of the real format with two MIIC steps and no
    captures: `analyze` finds missing groups in it."""
    rec = RunRecord.create(path, config={"measurement": {}}, seeds={"measure": 0},
                           device={"url": "emu://"}, software_version="test")
    for i in range(2):
        rec.write_arrays(f"miic/iteration_{i:03d}", {"drive": np.full(4000, float(i))},
                         units={"drive": "V"})
        rec.complete_step(f"miic_{i:03d}")
    rec.finalize() if finalize else rec.close()


def build_world(root: Path) -> dict[str, Path]:
    """Files a user may point the CLI at: records, broken records, configs."""
    w = {"root": root}
    make_record(w.setdefault("run", root / "run.h5"))
    make_record(w.setdefault("part", root / "part.h5"), finalize=False)
    w["trunc"] = root / "trunc.h5"
    w["trunc"].write_bytes(w["run"].read_bytes()[:5000])
    w["text"] = root / "notes.h5"
    w["text"].write_text("these are my notes, not HDF5\n")
    w["foreign"] = root / "foreign.h5"
    with h5py.File(w["foreign"], "w") as f:
        f["x"] = np.arange(3)
    w["empty"] = root / "empty.h5"
    w["empty"].write_bytes(b"")
    w["unknown_key"] = root / "unknown_key.toml"
    w["unknown_key"].write_text("[miic]\nmax_iteratoins = 3\n")
    w["bad_value"] = root / "bad_value.toml"
    w["bad_value"].write_text("[excitation]\ncutoff_hz = -5.0\n")
    w["emu_unknown"] = root / "emu_unknown.toml"
    w["emu_unknown"].write_text("[piezo]\nresonanse_hz = 3700.0\n")
    w["not_toml"] = root / "not_toml.toml"
    w["not_toml"].write_text("[miic\nmax_iterations = = 3\n")
    w["short"] = root / "short.toml"
    w["short"].write_text(SHORT)
    w["dir"] = root / "adir"
    w["dir"].mkdir()
    return w


def digest(paths) -> dict[str, str]:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in paths
            if p.is_file()}


def run_cli(argv: list[str], cwd: Path) -> tuple[int, str, str]:
    """`spmdaq ARGV` in this process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    old = Path.cwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                rc = main(argv)
            except SystemExit as exc:  # argparse: usage errors (2) and --help (0)
                rc = exc.code if isinstance(exc.code, int) else 1
    finally:
        os.chdir(old)
    return rc, out.getvalue(), err.getvalue()


def assert_one_line_error(rc: int, err: str, *needles: str) -> None:
    lines = err.strip().splitlines()
    assert rc != 0, err
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert lines[0].startswith("spmdaq")
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.fixture
def world(tmp_path):
    return build_world(tmp_path)


# ------------------------------------------------------------------------ the transcripts


@pytest.mark.parametrize(("argv", "needles"), [
    (["measure", "--max-iterations", "-3"], ["--max-iterations -3", "run.h5 was not changed"]),
    (["measure", "--device", DEAD], ["--overwrite", "run.h5 was not changed"]),
    (["measure"], ["already holds a complete run record", "--overwrite"]),
    (["measure", "--device", DEAD, "--overwrite"],
     ["Connection refused", "run.h5 was not changed"]),
    (["measure", "--overwrite", "--seed", "-1"], ["--seed -1"]),
    (["measure", "--overwrite", "--config", "unknown_key.toml"], ["miic.max_iteratoins"]),
    (["measure", "--resume", "run.h5"], ["complete run record"]),
    (["measure", "--overwrite", "--device", "garbage"], ["not a device URL"]),
    (["measure", "--overwrite", "--json", "adir", "--device", DEAD], ["is a directory"]),
    (["analyze", "notes.h5"], ["not an HDF5 file"]),
    (["analyze", "trunc.h5"], ["truncated HDF5 file (5000 of"]),
])
def test_bad_input_leaves_the_good_record_byte_identical(world, argv, needles):
    before = digest(world["root"].iterdir())
    rc, _, err = run_cli(argv, world["root"])
    assert_one_line_error(rc, err, *needles)
    assert digest(world["root"].iterdir()) == before
    assert sorted(p.name for p in world["root"].iterdir()) == sorted(
        [Path(k).name for k in before] + ["adir"])  # nothing left behind (no lock, no tmp)


# ------------------------------------------------------------------------ one line per class


@pytest.mark.parametrize(("argv", "needles"), [
    # truncated, foreign, empty, missing files
    (["analyze", "empty.h5"], ["not an HDF5 file"]),
    (["analyze", "foreign.h5"], ["not a spmdaq run record"]),
    (["analyze", "missing.h5"], ["no such run record"]),
    (["analyze", "adir"], ["is a directory"]),
    (["plot", "trunc.h5", "--out", "figs"], ["truncated"]),
    (["plot", "notes.h5", "--out", "figs"], ["not an HDF5 file"]),
    (["measure", "--resume", "trunc.h5", "--device", DEAD], ["truncated"]),
    (["measure", "--resume", "foreign.h5", "--device", DEAD], ["not a spmdaq run record"]),
    (["measure", "--resume", "missing.h5"], ["no such run record"]),
    # missing groups
    (["analyze", "run.h5"], ["no group 'calibration'"]),
    (["plot", "run.h5", "--out", "figs"], ["no figure could be drawn", "no capture/pdms"]),
    (["measure", "--resume", "part.h5", "--device", DEAD], ["cannot be resumed",
                                                           "no measurement configuration"]),
    # unknown keys and bad values, in files and flags
    (["measure", "--out", "n.h5", "--config", "unknown_key.toml"], ["unknown config key"]),
    (["measure", "--out", "n.h5", "--config", "bad_value.toml"], ["cutoff_hz", "> 0"]),
    (["measure", "--out", "n.h5", "--config", "not_toml.toml"], ["not valid TOML"]),
    (["measure", "--out", "n.h5", "--config", "missing.toml"], ["cannot read config"]),
    (["measure", "--out", "n.h5", "--target-error", "nan"], ["--target-error nan"]),
    (["measure", "--out", "n.h5", "--max-iterations", "many"], ["invalid int value"]),
    (["measure", "--out", "adir"], ["is a directory"]),
    (["measure", "--out", "nodir/run.h5"], ["does not exist"]),
    (["emulate", "--config", "emu_unknown.toml"], ["resonanse_hz"]),
    (["emulate", "--config", "not_toml.toml"], []),
    (["emulate", "--tcp", "127.0.0.1:http"], ["HOST:PORT"]),
    (["discover", "--timeout", "-1"], ["--timeout"]),
    (["discover", "--timeout", "inf"], ["--timeout"]),
    (["console", "--device", "garbage"], ["not a device URL"]),
    (["console", "--device", "ftp://x"], ["no spmdaq backend"]),
    (["map", "--definitely-not-a-flag"], []),
    (["frobnicate"], ["invalid choice"]),
])
def test_each_error_class_is_one_line(world, argv, needles):
    before = digest(world["root"].iterdir())
    rc, _, err = run_cli(argv, world["root"])
    assert_one_line_error(rc, err, *needles)
    assert digest(world["root"].iterdir()) == before
    assert not (world["root"] / "n.h5").exists()


def spmdaq_cli(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "spmdaq", *args], capture_output=True,
                          text=True, timeout=300, **kw)


def test_full_disk_under_stdout_is_one_line():
    with open("/dev/full", "w") as full:
        proc = subprocess.run([sys.executable, "-m", "spmdaq", "emulate", "--print-config"],
                              stdout=full, stderr=subprocess.PIPE, text=True, timeout=120)
    assert_one_line_error(proc.returncode, proc.stderr, "No space left on device")


def unprivileged() -> list[str]:
    """A command prefix that runs without root's permission override (root reads every
    file): setpriv dropping CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH."""
    if os.geteuid() != 0:
        return []
    if shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: file permissions cannot be tested")
    caps = "-dac_override,-dac_read_search"
    return ["setpriv", f"--bounding-set={caps}", f"--inh-caps={caps}"]


def test_permission_errors_are_one_line(tmp_path, world):
    """An unreadable record and an unwritable directory."""
    secret = tmp_path / "secret.h5"
    shutil.copy(world["run"], secret)
    secret.chmod(0o000)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    prefix = [*unprivileged(), sys.executable, "-m", "spmdaq"]
    try:
        for args, needles in ((["analyze", str(secret)], ["ermission denied", "secret.h5"]),
                              (["measure", "--out", str(ro / "run.h5")],
                               ["ermission denied", "ro"])):
            proc = subprocess.run([*prefix, *args], capture_output=True, text=True,
                                  timeout=300, cwd=tmp_path)
            assert_one_line_error(proc.returncode, proc.stderr, *needles)
        assert list(ro.iterdir()) == []
    finally:
        ro.chmod(0o755)
        secret.chmod(0o644)


# ------------------------------------------------------------------------ concurrency


# two_measures (tests/conftest.py): two `spmdaq measure` of SHORT started together in one
# directory; its winner's record is shared with tests/test_resume.py


def test_two_measures_started_together_never_write_one_record(two_measures):
    root, results = two_measures
    ok = [r for r in results if r[1] == 0]
    refused = [r for r in results if r[1] != 0]
    assert len(ok) == 1 and len(refused) == 1, [(r[1], r[3][-500:]) for r in results]
    assert_one_line_error(refused[0][1], refused[0][3].strip().splitlines()[-1])
    assert ("being written by another run" in refused[0][3]
            or "already holds a complete run record" in refused[0][3])
    rec = open_record(root / "run.h5")
    assert rec.complete
    creators = [s for s in rec.sessions if s["mode"] == "create"]
    assert [s["pid"] for s in creators] == [ok[0][0]]  # the record is the winner's alone
    assert sorted(p.name for p in root.iterdir()) == ["run.h5", "short.toml"]


def content(path: Path, skip: str = "analysis") -> dict[str, str]:
    """Digest of every group's attributes and every dataset outside `skip`."""
    out: dict[str, str] = {}

    def visit(name, obj):
        if name == skip or name.startswith(skip + "/"):
            return
        h = hashlib.sha256(repr(sorted((k, repr(v)) for k, v in obj.attrs.items())).encode())
        if isinstance(obj, h5py.Dataset):
            h.update(np.asarray(obj[()]).tobytes() if obj.dtype.kind != "O"
                     else repr(obj[()]).encode())
        out[name] = h.hexdigest()

    with h5py.File(path, "r") as f:
        visit("/", f)
        f.visititems(visit)
    return out


def test_only_analyze_may_change_a_record_and_only_its_analysis_group(two_measures, tmp_path):
    root, _ = two_measures
    rec = tmp_path / "run.h5"
    shutil.copy(root / "run.h5", rec)
    base = content(rec)
    for argv, may_change in ((["analyze", "run.h5", "--json", "a.json"], True),
                             (["plot", "run.h5", "--out", "figs"], False),
                             (["measure"], False),
                             (["measure", "--resume", "run.h5"], False),
                             (["measure", "--overwrite", "--device", DEAD], False),
                             (["measure", "--out", "run.h5", "--seed", "-4"], False)):
        raw = rec.read_bytes()
        rc, _, err = run_cli(argv, tmp_path)
        assert "Traceback" not in err
        if argv[0] == "measure":
            assert_one_line_error(rc, err)
        else:
            assert rc == 0, err
        if not may_change:
            assert rec.read_bytes() == raw, argv
        assert content(rec) == base, argv  # outside /analysis nothing ever changes
    assert open_record(rec).complete


# ------------------------------------------------------------------------ fuzz

TABLES = ["measure", "excitation", "miic", "calibration", "approach", "analysis", "daq",
          "piezo", "cantilever", "samples", "noise", "engine", "faults", "stage", "bogus"]
KEYS = ["seed", "sample_rate", "max_iterations", "target_error", "duration", "copies",
        "cutoff_hz", "band_hz", "prony_terms", "tip_radius", "skip", "spring_constant",
        "resonance_hz", "die_at_sample", "clock", "pdms", "rate", "x"]
FILES = ["run.h5", "part.h5", "trunc.h5", "notes.h5", "foreign.h5", "empty.h5", "missing.h5",
         "adir", "fuzz.toml", "new.h5", "adir/new.h5", "nodir/x.h5", "", "-",
         # vendor files (issue 24): a real JPK curve, a cut one, a cut Igor wave, an NT-MDT
         # export (no calibration stored), and outputs of export
         "curve.jpk-force", "cut.jpk-force", "cut.ibw", "nt.txt", "out.gwy", "out.csv"]
DEAD_URLS = [DEAD, "garbage", "ftp://x", "tcp://", "tcp://127.0.0.1:99999",
             "serial:///nonexistent/tty"]  # not "": that means the embedded emulator

toml_scalar = st.one_of(
    st.integers(-2**70, 2**70).map(str), st.floats(allow_nan=True).map(
        lambda x: "nan" if x != x else ("inf" if x == float("inf") else
                                        ("-inf" if x == float("-inf") else repr(x)))),
    st.booleans().map(lambda b: "true" if b else "false"),
    st.text(max_size=8).map(lambda s: '"' + s.replace("\\", "\\\\").replace('"', '\\"')
                            .replace("\n", "\\n") + '"'),
    st.just("[1.0, 4500.0]"), st.just("[]"), st.just("1979-05-27T07:32:00Z"),
    st.just("{a = 1}"))
toml_doc = st.one_of(
    st.lists(st.tuples(st.sampled_from(TABLES),
                       st.lists(st.tuples(st.sampled_from(KEYS), toml_scalar), max_size=4)),
             max_size=4).map(lambda tables: "".join(
                 f"[{t}]\n" + "".join(f"{k} = {v}\n" for k, v in kv) for t, kv in tables)),
    st.text(max_size=60))  # anything, mostly not TOML
token = st.one_of(st.sampled_from(FILES), st.sampled_from(["-3", "0", "1", "nan", "1e309",
                                                          "-1", "x", "--", "0.05", "cone",
                                                          "gwy", "csv", "gsf", "40e-9+-5%",
                                                          "force=1e-9", "youngs_modulus"]),
                  st.text(max_size=12))
FLAGS = {
    "measure": ["--config", "--out", "--json", "--seed", "--max-iterations",
                "--target-error", "--resume", "--overwrite", "--bogus"],
    "analyze": ["--json", "--config", "--workers", "--phases", "--bogus", "--tip-shape",
                "--tip-radius", "--tip-half-angle", "--poisson", "--spring-constant",
                "--invols", "--baseline", "--fit-range", "--out"],
    "plot": ["--out", "--bogus", "--config", "--tip-radius", "--spring-constant"],
    "export": ["--format", "--out", "--map", "--bogus"],
    "emulate": ["--config", "--clock", "--serial", "--tcp", "--token", "--advertise"],
    "discover": ["--json", "--bogus"],
    "console": ["--bogus"],
    "map": ["--out", "--overwrite", "--config", "--json", "--resume", "--seed", "--grid",
            "--size", "--origin", "--period", "--site", "--bogus"],
}


for _flags in FLAGS.values():  # the global manners, on every verb
    _flags += ["-q", "-v", "--log"]


def _exception_class_names() -> set[str]:
    """Every exception class of Python's builtins and of the spmdaq and firmware_sim modules
    (imported here by walking the packages), except the plain words Error/Warning/Exception."""
    import builtins
    import importlib
    import inspect
    import pkgutil

    import firmware_sim
    import spmdaq

    names = {n for n, v in vars(builtins).items()
             if isinstance(v, type) and issubclass(v, BaseException)}
    for pkg in (spmdaq, firmware_sim):
        for mod in pkgutil.walk_packages(pkg.__path__, f"{pkg.__name__}."):
            if mod.name.endswith("__main__"):
                continue
            try:
                module = importlib.import_module(mod.name)
            except Exception:  # an optional extra (nidaqmx) that is not installed
                continue
            names |= {n for n, v in inspect.getmembers(module, inspect.isclass)
                      if issubclass(v, BaseException)}
    return names - {"Error", "Warning", "Exception"}


CLASS_NAMES = __import__("re").compile(
    r"\b(" + "|".join(sorted(_exception_class_names(), key=len, reverse=True)) + r")\b")


@st.composite
def argv_strategy(draw) -> list[str]:
    verb = draw(st.sampled_from([*FLAGS, "nonsense"]))
    if verb == "nonsense":
        return draw(st.lists(token, max_size=4))
    rest: list[str] = []
    for _ in range(draw(st.integers(0, 5))):
        if draw(st.booleans()):
            rest.append(draw(st.sampled_from(FLAGS[verb])))
        rest.append(draw(token))
    if verb in ("analyze", "plot", "export") and draw(st.booleans()):
        rest.insert(0, draw(st.sampled_from(FILES)))
    # never a real measurement, a served target or a long listen per example:
    if verb in ("measure", "map", "console"):
        rest += ["--device", draw(st.sampled_from(DEAD_URLS if verb != "console"
                                                  else ["garbage", "ftp://x", ""]))]
    elif verb == "emulate":
        rest.append("--print-config")
    elif verb == "discover":
        rest += ["--timeout", draw(st.sampled_from(["0.05", "-1", "0", "nan", "inf", "x",
                                                    "1e9"]))]
    return [verb, *rest]


class Fuzz:
    def __init__(self, root: Path):
        self.world = build_world(root)
        self.root = root
        vendor = Path(__file__).parent / "data" / "vendor"
        jpk = (vendor / "fmt-jpk-fd_spot3-0192.jpk-force").read_bytes()
        (root / "curve.jpk-force").write_bytes(jpk)
        (root / "cut.jpk-force").write_bytes(jpk[: len(jpk) // 2])
        (root / "cut.ibw").write_bytes(
            (vendor / "fmt-igor-fd_SiN_FD_plot.ibw").read_bytes()[:20000])
        shutil.copy(vendor / "fmt-ntmdt-txt-fd_2015_01_17_gel4-0,1_mQ_adh_6B_Curve_DFL_Height_"
                    "51.txt", root / "nt.txt")
        self.protected = [self.world[k] for k in ("run", "part", "trunc", "text", "foreign",
                                                  "empty")]
        self.protected += [root / n for n in ("curve.jpk-force", "cut.jpk-force", "cut.ibw",
                                              "nt.txt")]
        self.initial = set(root.rglob("*")) | {root / "fuzz.toml"}
        self.before = digest(self.protected)
        self.counts: dict[str, int] = {}

    def check(self, doc: str, argv: list[str]) -> None:
        (self.root / "fuzz.toml").write_text(doc)
        rc, out, err = run_cli(argv, self.root)
        assert "Traceback" not in out + err, (argv, err)
        leaked = CLASS_NAMES.search(err)  # "ValueError: ...", "(RecordError)", ...
        assert leaked is None, (argv, leaked.group(0) if leaked else "", err)
        assert rc in (0, 1, 2, 130), (argv, rc)
        if rc != 0:
            lines = err.strip().splitlines()
            assert lines and lines[-1].strip(), (argv, rc, err)  # the reason is printed
        assert digest(self.protected) == self.before, argv  # no existing record changed
        assert not list(self.root.glob(".*.tmp")) and not list(self.root.glob("*.lock"))
        for p in sorted(set(self.root.rglob("*")) - self.initial, reverse=True):
            if p.is_dir():  # fresh outputs (files or figure directories) go again
                shutil.rmtree(p, ignore_errors=True)
            elif p.exists():
                p.unlink()
        key = argv[0] if argv and argv[0] in FLAGS else "other"
        self.counts[f"{key} rc={rc}"] = self.counts.get(f"{key} rc={rc}", 0) + 1


@pytest.fixture(scope="module")
def fuzz(tmp_path_factory):
    f = Fuzz(tmp_path_factory.mktemp("fuzz"))
    yield f
    if f.counts:  # shown with -s: the figures of the README's reliability table
        print(f"\nCLI fuzz: {sum(f.counts.values())} examples, exit statuses "
              f"{dict(sorted(f.counts.items()))}")


@settings(max_examples=300, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(doc=toml_doc, argv=argv_strategy())
def test_fuzz_random_toml_and_argv(fuzz, doc, argv):
    fuzz.check(doc, argv)


@pytest.mark.soak
@settings(max_examples=10_000, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(doc=toml_doc, argv=argv_strategy())
def test_fuzz_random_toml_and_argv_soak(fuzz, doc, argv):
    fuzz.check(doc, argv)


@pytest.mark.parametrize(("argv", "needle"), [
    (["analyze", "cut.jpk-force"], "cut.jpk-force: not a readable JPK"),
    (["analyze", "cut.ibw", "--spring-constant", "1"], "cut.ibw: not a readable Asylum"),
    (["analyze", "nt.txt"], "--spring-constant and --invols"),
    (["analyze", "curve.jpk-force", "--tip-shape", "bogus"], "--tip-shape 'bogus'"),
    (["analyze", "curve.jpk-force", "--json", "adir"], "adir exists: not overwritten"),
    (["analyze", "curve.jpk-force", "--json", "nodir/x.json"], "--json nodir/x.json"),
    (["analyze", "curve.jpk-force", "--config", "notes.h5"], "--config notes.h5: not TOML"),
    (["export", "run.h5", "--format", "gwy", "--out", "out.gwy"], "run.h5 is a run record"),
    (["export", "cut.jpk-force", "--format", "csv", "--out", "out.csv"], "cut.jpk-force"),
    (["export", "trunc.h5", "--format", "csv", "--out", "out.csv"], "trunc.h5"),
    (["export", "curve.jpk-force", "--format", "csv", "--out", "run.h5"], "run.h5 exists"),
    (["export", "curve.jpk-force", "--format", "csv", "--out", "nodir/o.csv"], "nodir"),
    (["plot", "cut.ibw"], "cut.ibw: not a readable"),
    (["plot", "nt.txt", "--out", "x"], "--spring-constant and --invols"),
])
def test_vendor_files_and_export_fail_in_one_line_without_class_names(tmp_path, argv, needle):
    """The verbs of issue 24 (vendor files, export) under the fuzz test's rules, on the
    inputs that reach their own error paths (the random fuzz rarely gets that far)."""
    Fuzz(tmp_path).check("", argv)
    rc, _, err = run_cli(argv, tmp_path)
    assert_one_line_error(rc, err, needle)


def test_fuzz_outcomes_cover_every_verb(fuzz):
    """Runs after the CI fuzz (same module fixture): every verb was exercised and rejected
    at least once; prints the outcome counts (README reliability table)."""
    if not fuzz.counts:
        pytest.skip("the fuzz test did not run in this session")
    assert sum(fuzz.counts.values()) >= 300
    for verb in FLAGS:
        assert any(k.startswith(f"{verb} rc=") and not k.endswith("rc=0")
                   for k in fuzz.counts), (verb, fuzz.counts)


# ------------------------------------------------------------------ the usual manners


def test_version_prints_the_installed_version(tmp_path):
    from importlib.metadata import version

    rc, out, err = run_cli(["--version"], tmp_path)
    assert rc == 0 and out.strip() == f"spmdaq {version('spmdaq')}" and err == ""


def test_map_help_shows_defaults_and_the_required_arguments(tmp_path):
    rc, out, _ = run_cli(["map", "--help"], tmp_path)
    assert rc == 0
    assert "--out map.h5" in out and "(default: map.h5)" in out
    head, _, required = out.partition("required (unless --resume map.h5):")
    assert required, out
    section = required.split("\n\n")[0]
    for flag in ("--site NAME", "--grid NXxNY", "--size LX[xLY]"):
        assert flag in section and flag not in head.split("options:")[-1]
    rc, out, _ = run_cli(["--help"], tmp_path)
    assert "exit status:" in out and "130  interrupted" in out
    rc, out, _ = run_cli(["plot", "--help"], tmp_path)
    assert "output directory (default: figures)" in out


def synthetic_map(path: Path) -> Path:
    """An analysed 3x2 map record (instantaneous modulus and J(t) only), written directly."""
    import json

    from spmdaq.maps.grid import Grid
    from spmdaq.maps.store import FORMAT, FORMAT_VERSION

    t = np.geomspace(1e-4, 0.04, 20)
    with h5py.File(path, "w") as f:
        f.attrs["format"], f.attrs["format_version"] = FORMAT, FORMAT_VERSION
        f.attrs["status"], f.attrs["site"] = "complete", "pdms"
        f.attrs["grid"] = json.dumps(Grid(3, 2, 3e-6, 2e-6).as_dict())
        f.create_dataset("config", data=json.dumps({"measurement": {}, "emulator": None}))
        f.create_dataset("analysis/maps/instantaneous_modulus",
                         data=np.array([[6e5, 6.1e5, 6.2e5], [6.05e5, 6.15e5, 6.3e5]])
                         ).attrs["units"] = "Pa"
        f.create_dataset("analysis/creep_t", data=t)
        f.create_dataset("analysis/creep_J", data=np.tile(1.6e-6 + 0 * t, (6, 1)))
        f.create_dataset("analysis/result", data=json.dumps({}))
    return path


def test_quiet_leaves_only_the_result_and_log_writes_a_timestamped_log(tmp_path):
    import re

    rec = synthetic_map(tmp_path / "map.h5")
    rc, out, err = run_cli(["-q", "plot", str(rec), "--out", "figs"], tmp_path)
    assert rc == 0 and err == ""
    expected = sorted(str(Path("figs") / f"map_{n}.png")
                      for n in ("instantaneous_modulus", "creep_pixels"))
    assert sorted(out.split("\n")[:-1]) == expected  # the result: one path a line, no more
    # the same flag after the verb, and a map plot prints what a run plot prints: the paths
    rc, out2, err = run_cli(["plot", str(rec), "--out", "figs", "-q"], tmp_path)
    assert rc == 0 and out2 == out and err == ""
    log = tmp_path / "run.log"
    rc, _, err = run_cli(["--log", str(log), "analyze", "missing.h5"], tmp_path)
    assert rc == 1 and err.count("\n") == 1
    lines = log.read_text().splitlines()
    stamp = r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3} "
    assert all(re.match(stamp, line) for line in lines), lines
    assert re.match(stamp + r"INFO +spmdaq: spmdaq analyze started: --log \S+ analyze "
                    r"missing\.h5$", lines[0])
    assert any(re.match(stamp + r"ERROR +spmdaq\.stderr: " + re.escape(err.strip()) + "$", ln)
               for ln in lines), lines
    assert re.match(stamp + r"INFO +spmdaq: spmdaq analyze ended with exit status 1$",
                    lines[-1])
    # a log that cannot be opened is one line and exit status 2, before anything runs
    rc, _, err = run_cli(["--log", str(tmp_path / "nodir" / "x.log"), "analyze", "x.h5"],
                         tmp_path)
    assert rc == 2 and "--log" in err and "No such file or directory" in err
    assert err.count("\n") == 1


def test_an_error_without_a_message_or_with_a_class_name_reads_as_words():
    from spmdaq.cli import error_line

    class StageJammed(RuntimeError):
        pass

    assert error_line(ValueError("grid 0x4: NX must be >= 1")) == "grid 0x4: NX must be >= 1"
    assert error_line(StageJammed()) == "stage jammed"
    assert error_line(KeyError("missing key 'x'")) == "missing key 'x'"
    assert error_line(RuntimeError("run.h5 cannot be resumed (KeyError: 'measure')")) == (
        "run.h5 cannot be resumed ('measure')")
    assert error_line(FileNotFoundError(2, "No such file or directory", "a.h5")) == (
        "No such file or directory: a.h5")
    assert error_line(OSError(28, "No space left on device", "b.h5")).endswith(
        "(disk full or file size limit)")


def test_the_map_analysis_reports_progress_as_each_batch_finishes():
    import dask

    from spmdaq.maps.analysis import _compute

    tasks = [dask.delayed(lambda i: i * i, pure=True)(i) for i in range(5)]
    done: list[int] = []
    assert _compute(tasks, None, 2, done.append) == [0, 1, 4, 9, 16]
    assert sorted(done) == [0, 1, 2, 3, 4]
