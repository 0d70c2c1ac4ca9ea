"""Task files: the built-in file reproduces today's defaults, and bad files get clear errors.

References: ``contactjax.task`` / ``segment.AnalysisConfig`` (the hard-coded defaults the
built-in file must equal), hand-written matrices, and the default ``analyze`` (the
``--task`` run on the built-in file must give exactly its result).
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from contactjax import cli, task
from contactjax.segment import AnalysisConfig
from contactjax.taskfile import TaskFileError, builtin_task_path, load_model, load_task, parse_task

BUILTIN = builtin_task_path()
EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _doc():
    with open(BUILTIN, "rb") as fh:
        return tomllib.load(fh)


def _dump(doc) -> str:
    """Minimal TOML writer for the test documents (tables, arrays of tables, scalars, lists)."""

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"
        return repr(v)

    lines = []
    for k, v in doc.items():
        if isinstance(v, dict) and k != "states":
            lines.append(f"[{k}]")
            for kk, vv in v.items():
                if isinstance(vv, dict) and k == "parameters":
                    lines.append(f"{kk} = {val(vv)}")
                else:
                    lines.append(f"{kk} = {val(vv)}")
        elif k == "states":
            for st in v:
                lines.append("[[states]]")
                lines.extend(f"{kk} = {val(vv)}" for kk, vv in st.items())
    return "\n".join(lines) + "\n"


def _write(tmp_path, doc, name="task.toml") -> Path:
    p = tmp_path / name
    p.write_text(_dump(doc))
    return p


# --------------------------------------------------------------------------- built-in file


def test_builtin_file_reproduces_defaults():
    spec = load_task(BUILTIN)
    assert spec.engine == "peg_in_hole"
    assert spec.state_names == ("free", "face", "tilted_entry", "inserted")
    assert spec.analysis_config() == AnalysisConfig()
    np.testing.assert_array_equal(spec.allowed, task.ALLOWED)
    np.testing.assert_array_equal(spec.initial_probabilities(), task.initial_probabilities("flexible"))
    for dt in (0.001, 0.02, 0.04, 1.5):
        np.testing.assert_array_equal(spec.transition_matrix(dt), task.transition_matrix("flexible", dt, 2.0))


def test_builtin_engine_takes_the_stride(tmp_path):
    """``analysis.stride_s`` reaches the built-in engine's AnalysisConfig (it used to be refused)."""
    doc = _doc()
    doc["analysis"]["stride_s"] = 0.04
    spec = load_task(_write(tmp_path, doc))
    assert spec.engine == "peg_in_hole"
    assert spec.analysis_config() == AnalysisConfig(stride_s=0.04)


@pytest.mark.parametrize("preset", ["rigid", "flexible"])
@pytest.mark.parametrize("mean_duration", [0.7, 3.0])
def test_builtin_presets_match_task_module(tmp_path, preset, mean_duration):
    doc = _doc()
    doc["hmm"]["preset"] = preset
    doc["hmm"]["mean_duration"] = mean_duration
    spec = load_task(_write(tmp_path, doc))
    cfg = spec.analysis_config()
    assert cfg.preset == preset and cfg.mean_duration == mean_duration
    np.testing.assert_array_equal(spec.initial_probabilities(), task.initial_probabilities(preset))
    for dt in (0.01, 0.02):
        np.testing.assert_array_equal(spec.transition_matrix(dt), task.transition_matrix(preset, dt, mean_duration))


def test_grow_method_reaches_the_analysis_config(tmp_path):
    doc = _doc()
    doc.setdefault("analysis", {})["grow_method"] = "newton"
    assert load_task(_write(tmp_path, doc)).analysis_config().grow_method == "newton"


def test_explicit_matrix_is_rescaled_to_the_analysis_step(tmp_path):
    doc = _doc()
    doc["task"]["engine"] = "generic"
    M = [[0.96, 0.02, 0.01, 0.01], [0.01, 0.98, 0.01, 0.0], [0.0, 0.01, 0.98, 0.01], [0.02, 0.0, 0.0, 0.98]]
    doc["hmm"] = {"matrix": M, "matrix_dt": 0.02, "initial": [1.0, 0.0, 0.0, 0.0]}
    spec = load_task(_write(tmp_path, doc))
    np.testing.assert_allclose(spec.transition_matrix(0.02), M, atol=1e-15)
    half = spec.transition_matrix(0.01)
    off = ~np.eye(4, dtype=bool)
    np.testing.assert_allclose(half[off], np.asarray(M)[off] / 2, atol=1e-15)
    np.testing.assert_allclose(half.sum(axis=1), 1.0, atol=1e-15)
    # zeros of an explicit matrix are structural: forbidden transitions
    assert not spec.allowed[1, 3] and not spec.allowed[2, 0] and spec.allowed[0, 1]
    np.testing.assert_array_equal(spec.initial_probabilities(), [1, 0, 0, 0])


# --------------------------------------------------------------------------- validation


def _generic(doc):
    doc["task"]["engine"] = "generic"
    return doc


def _set(path, value, generic=False):
    def f(doc):
        d = doc
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
        return _generic(doc) if generic else doc

    return f


def _del_state_model(doc):
    doc["states"][1]["model"] = "builtin:nonesuch"
    return doc


BAD = [
    ("unknown top-level key", _set(["windows"], {"a": 1}), "windows", "unknown key"),
    ("unknown analysis key", _set(["analysis", "window"], 0.5), "analysis.window", "unknown key"),
    ("negative window", _set(["analysis", "window_s"], -0.5), "analysis.window_s", "must be >"),
    ("string number", _set(["analysis", "cond_max"], "big"), "analysis.cond_max", "expected a number"),
    ("one pass", _set(["analysis", "passes"], 1), "analysis.passes", ">= 2"),
    ("unknown engine", _set(["task", "engine"], "magic"), "task.engine", "unknown engine"),
    ("unknown preset", _set(["hmm", "preset"], "loose"), "hmm.preset", "unknown preset"),
    ("unknown state in forbidden", _set(["hmm", "forbidden"], [["face", "jammed"]]), "hmm.forbidden[0]", "unknown state 'jammed'"),
    ("unknown state in likely_next", _set(["hmm", "likely_next"], {"free": "flying"}, True), "hmm.likely_next.free", "unknown state 'flying'"),
    ("likely next is forbidden", _set(["hmm", "likely_next"], {"face": "inserted"}, True), "hmm.likely_next.face", "forbidden"),
    ("unknown built-in model", _del_state_model, "states[1].model", "unknown built-in model 'nonesuch'"),
    ("unknown module", _set(["states", 1, "model"], "no_such_module_xyz:Model"), "states[1].model", "cannot import module"),
    ("unknown class", _set(["states", 1, "model"], "contactjax.tasks.models:Nope"), "states[1].model", "has no class 'Nope'"),
    ("missing model file", _set(["states", 1, "model"], "nowhere/model.py:M"), "states[1].model", "not found"),
    ("model without colon", _set(["states", 1, "model"], "plane"), "states[1].model", "unknown model 'plane'"),
    ("duplicate state", _set(["states", 2, "name"], "face"), "states[2].name", "declared twice"),
    ("common not a parameter", _set(["states", 1, "common"], ["peg_radius", "colour"]), "states[1].common", "'colour' is not a parameter"),
    ("parameter neither common nor per window", _set(["states", 1, "common"], ["peg_radius"]), "states[1]", "neither common nor per_window"),
    ("unknown parameter", _set(["parameters"], {"peg_colour": {"init": 1.0}}), "parameters.peg_colour", "unknown parameter"),
    ("init outside bounds", _set(["parameters"], {"peg_radius": {"init": 0.2}}), "parameters.peg_radius.init", "outside its bounds"),
    ("bad bounds", _set(["parameters"], {"peg_radius": {"bounds": [0.01, 0.001]}}), "parameters.peg_radius.bounds", "not below"),
    ("initial outside [0, 1]", _set(["hmm", "initial"], [1.2, -0.2, 0.0, 0.0], True), "hmm.initial[0]", "outside [0, 1]"),
    ("initial not summing to 1", _set(["hmm", "initial"], [0.5, 0.2, 0.2, 0.0], True), "hmm.initial", "sum to 0.9"),
    ("initial wrong length", _set(["hmm", "initial"], [1.0, 0.0], True), "hmm.initial", "list of 4"),
    ("row not summing to 1", _set(["hmm", "matrix"], [[0.9, 0.05, 0.0, 0.0]] * 4, True), "hmm.matrix[0]", "row of state 'free' sums to 0.95, not 1"),
    ("matrix probability > 1", _set(["hmm", "matrix"], [[1.5, -0.5, 0.0, 0.0]] + [[0.25] * 4] * 3, True), "hmm.matrix[0][0]", "outside [0, 1]"),
    ("forbidden transition nonzero", _set(["hmm", "matrix"], [[0.25] * 4] * 4, True), "hmm.matrix[1][3]", "forbidden transition face -> inserted"),
    ("matrix without matrix_dt", _set(["hmm", "matrix"], [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]], True), "hmm.matrix_dt", "needs matrix_dt"),
    ("window too short for a model", _set(["analysis", "window_s"], 0.05), "analysis.window_s", "too few to fit the 5 parameters of state 'face'"),
    ("built-in engine with other states", _set(["states", 3, "model"], "builtin:face"), "task.engine", "peg_in_hole engine runs exactly"),
    ("built-in engine with per-state durations", _set(["hmm", "mean_duration"], [1.0, 2.0, 2.0, 2.0]), "hmm.mean_duration", "one mean duration"),
    ("built-in engine with another share", _set(["hmm", "likely_share"], 0.5), "hmm.likely_share", "uses 0.7"),
    ("negative stride", _set(["analysis", "stride_s"], -0.1), "analysis.stride_s", ">= 0"),
    ("unknown grow method", _set(["analysis", "grow_method"], "bfgs"), "analysis.grow_method", "'bfgs' is not one of"),
]


@pytest.mark.parametrize("what, mutate, key, problem", BAD, ids=[b[0] for b in BAD])
def test_bad_task_files_name_file_key_and_problem(tmp_path, what, mutate, key, problem):
    path = _write(tmp_path, mutate(_doc()), "bad_task.toml")
    with pytest.raises(TaskFileError) as ei:
        load_task(path)
    msg = str(ei.value)
    assert msg.startswith(f"{path}: key '{key}': "), msg
    assert problem in msg, msg


def test_window_check_counts_the_samples_a_window_holds(tmp_path):
    """The loader's count of a window's samples is what the engines build at max_rate
    (estimate.window_half, at least two a side): a 0.05 s window at 50 Hz holds 5 samples
    (the rounded window_s * max_rate + 1 said 3), a 0.15 s one 9."""
    from contactjax.estimate import make_windows, prepare_poses
    from contactjax.io import make_trial

    n = 40
    trial = make_trial(np.arange(n) / 50.0, np.zeros((n, 3)), np.tile([1.0, 0, 0, 0], (n, 1)))
    for window_s, want in ((0.05, 5), (0.15, 9)):
        assert make_windows(prepare_poses(trial, 50.0), window_s).mask.shape[1] == want
        doc = _doc()
        doc["analysis"]["window_s"] = window_s
        doc["analysis"]["max_rate"] = 50.0
        with pytest.raises(TaskFileError, match=f"holds at most {want} samples at max_rate 50 Hz"):
            load_task(_write(tmp_path, doc, f"w{want}.toml"))


def test_rigid_preset_needs_every_likely_next(tmp_path):
    doc = _generic(_doc())
    doc["hmm"]["preset"] = "rigid"
    doc["hmm"]["likely_next"] = {"free": "face"}
    with pytest.raises(TaskFileError, match="key 'hmm.likely_next': .*missing for 'face'"):
        load_task(_write(tmp_path, doc))


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(TaskFileError, match="nope.toml: task file not found"):
        load_task(tmp_path / "nope.toml")
    bad = tmp_path / "broken.toml"
    bad.write_text("[task\nname = 1\n")
    with pytest.raises(TaskFileError, match="broken.toml: not valid TOML"):
        load_task(bad)
    with pytest.raises(TaskFileError, match="at least two"):
        parse_task({"states": [{"name": "free"}]}, "x.toml")
    with pytest.raises(TaskFileError, match="no state has a contact model"):
        parse_task({"states": [{"name": "a"}, {"name": "b"}]}, "x.toml")


USER_MODEL = '''
import jax.numpy as jnp

class Tip:
    params = ("height", "tip")
    init = {"height": 0.0, "tip": 0.1}
    def gap(self, params, p, rot):
        return p[2] + params["tip"] * rot[2, 2] - params["height"]

class NoGap:
    params = ("height",)
    init = {"height": 0.0}

class Broken:
    def __init__(self, size):
        self.params = ("height",)
'''


def test_user_model_from_a_file_path(tmp_path):
    (tmp_path / "models").mkdir()
    (tmp_path / "models" / "tip.py").write_text(USER_MODEL)
    doc = {
        "task": {"name": "tip"},
        "states": [{"name": "free"}, {"name": "touch", "model": "models/tip.py:Tip"}],
    }
    p = _write(tmp_path, doc)
    spec = load_task(p)
    assert spec.engine == "generic" and spec.param_names == ("height", "tip")
    assert spec.init == {"height": 0.0, "tip": 0.1}
    # flexible preset without likely_next: the leaving mass goes evenly to the others
    np.testing.assert_allclose(spec.transition_matrix(0.02), [[0.99, 0.01], [0.01, 0.99]])
    for cls, problem in (("NoGap", "no gap(params, p, rot) method"), ("Broken", "Broken({}) failed")):
        doc["states"][1]["model"] = f"models/tip.py:{cls}"
        with pytest.raises(TaskFileError, match=problem.replace("(", r"\(").replace(")", r"\)").replace("{", r"\{").replace("}", r"\}")):
            load_task(_write(tmp_path, doc))


def test_builtin_models_load_by_module_and_by_name():
    a = load_model("builtin:face")
    b = load_model("contactjax.tasks.models:RimOnPlane", options={"normal": [0, 0, 2]})
    assert type(a) is type(b) and a.params == b.params
    np.testing.assert_allclose(b.n0, [0, 0, 1])


def test_example_task_file_loads():
    spec = load_task(EXAMPLES / "side_contact.toml")
    assert spec.state_names == ("free", "face", "side_on_rim")
    assert "hole_radius" in spec.param_names and spec.engine == "generic"
    assert not spec.allowed[1, 2] and not spec.allowed[2, 1]


# --------------------------------------------------------------------------- analyze --task


@pytest.mark.xdist_group("cli_trials")  # on test_cli's worker, after it: its programs are reused
def test_analyze_with_builtin_task_file_equals_default(tmp_path):
    from contactjax.io import save_trial
    from contactjax.simulate import simulate_many

    # test_cli's first trial: in a full run its compiled programs are reused here
    tr = simulate_many(2, 3, noise="medium", rate=50)[0]
    path = tmp_path / "t.npz"
    save_trial(path, tr)
    assert cli.main(["analyze", str(path), "--out", str(tmp_path / "default")]) == 0
    assert cli.main(["analyze", str(path), "--task", str(BUILTIN), "--out", str(tmp_path / "task")]) == 0
    a = json.loads((tmp_path / "default" / "t.json").read_text())
    b = json.loads((tmp_path / "task" / "t.json").read_text())
    for key in ("states", "properties", "uncertainties", "passes", "config"):
        assert a[key] == b[key], key


def test_analyze_with_bad_task_file_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[hmm]\npreset = 'loose'\n")
    rc = cli.main(["analyze", str(tmp_path / "missing.npz"), "--task", str(bad), "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "Traceback" not in err
