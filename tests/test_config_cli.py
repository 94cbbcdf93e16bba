"""The estimator's configuration and the flag set generated from it.

One flag set in every command that estimates (same names, defaults, help, checks and errors),
the presets, the configuration's defaults against the generators', and the names of benchmark
runs and caches, which must not change for the default configuration (an existing benchmark
folder is reused).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib.util
import inspect
import json
import re
from pathlib import Path

import pytest

from app.cli import main
from app.commands.estimator_flags import GROUP_TITLE, estimator_config
from app.estimation.config import PRESETS, EstimatorConfig, PPFConfig, RatingConfig, SiftConfig, legacy_dict
from app.estimation.estimator import METHODS

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ("estimate", "bop", "benchmark", "grasp")


def _run_demo():
    spec = importlib.util.spec_from_file_location("run_demo", ROOT / "run_demo.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def parser_of(name: str) -> argparse.ArgumentParser:
    """The parser `python -m app NAME` (or run_demo.py) parses with."""
    if name == "run_demo.py":
        return _run_demo().build_parser()
    import importlib

    from app.core.flags import OneLineParser

    p = OneLineParser(prog=f"python -m app {name}")
    importlib.import_module(f"app.commands.{name}").add_arguments(p)
    return p


def parse(name: str, argv: list[str], tmp: Path) -> argparse.Namespace:
    """`argv` after the arguments command `name` requires."""
    base = {"estimate": ["--library", tmp, "--object", "box"], "grasp": ["--library", tmp, "--object", "box"],
            "bop": ["--dataset", tmp, "--out", tmp / "r.csv"], "benchmark": ["--out", tmp / "rep"]}.get(name, [])
    return parser_of(name).parse_args([str(a) for a in base] + argv)


def estimator_actions(p: argparse.ArgumentParser) -> dict[str, tuple]:
    (group,) = [g for g in p._action_groups if g.title == GROUP_TITLE]
    return {a.option_strings[0]: (tuple(a.option_strings), a.dest, a.help, a.type, a.choices, a.metavar, a.nargs,
                                  a.const, a.default, a.required) for a in group._group_actions}


def help_section(text: str) -> str:
    """The estimator group of a --help text."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("estimator ("))
    end = next((i for i in range(start + 1, len(lines)) if lines[i] and not lines[i].startswith(" ")), len(lines))
    return "\n".join(lines[start:end]).strip()


def test_every_estimating_command_has_the_same_estimator_flags():
    ref = estimator_actions(parser_of("estimate"))
    assert {"--preset", "--method", "--scorer", "--align", "--exact-top", "--no-icp", "--seed"} <= set(ref)
    for name in ("bop", "grasp", "run_demo.py"):
        assert estimator_actions(parser_of(name)) == ref, name
    bench = estimator_actions(parser_of("benchmark"))  # runs several methods: --methods, not --method
    assert bench == {k: v for k, v in ref.items() if k != "--method"}
    assert ref["--method"][4] == METHODS


def test_the_help_lists_the_same_flags_and_defaults(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "100")
    sections = {}
    for name in ("estimate", "bop"):
        assert main([name, "--help"]) == 0
        sections[name] = help_section(capsys.readouterr().out)
    sections["run_demo.py"] = help_section(parser_of("run_demo.py").format_help())
    assert sections["estimate"] == sections["bop"] == sections["run_demo.py"]
    text = " ".join(sections["bop"].split())
    d = EstimatorConfig()
    for flag, value in (("--align", d.rating.align_iterations), ("--exact-top", d.rating.exact_top_n),
                        ("--exact-subsets", d.rating.exact_subsets), ("--refine-top-k", d.refine.top_k),
                        ("--ppf-top-k", d.ppf.top_k), ("--seed", d.seed)):
        assert re.search(rf"{flag} \S+ .*?default: {value}\)", text), flag


def test_the_flags_users_scripts_use_still_work():
    before = {"estimate": ["--method", "--scorer", "--no-icp", "--refine-top-k", "--align", "--exact-top",
                           "--exact-subsets", "--no-support-plane", "--no-turns", "--calibration", "--min-confidence",
                           "--seed", "--instances"],
              "bop": ["--method", "--seed", "--refine-top-k", "--align", "--exact-top", "--exact-subsets",
                      "--no-support-plane", "--no-turns", "--single-instance"],
              "benchmark": ["--weights", "--methods"], "grasp": ["--seed", "--method", "--scorer", "--min-confidence"],
              "run_demo.py": ["--method", "--min-confidence", "--seed"]}
    for name, flags in before.items():
        known = parser_of(name)._option_string_actions
        assert [f for f in flags if f not in known] == [], name


ARGV = ["--align", "1", "--exact-top", "8", "--exact-subsets", "0", "--no-support-plane", "--no-icp",
        "--refine-top-k", "2", "--no-turns", "--ppf-top-k", "30", "--ppf-ref-step", "20", "--sift-max", "50",
        "--min-confidence", "0.7", "--calibration", "cal.json", "--seed", "9"]


def test_the_flags_give_the_same_configuration_everywhere(tmp_path):
    want = EstimatorConfig().replace(
        rating__align_iterations=1, rating__exact_top_n=8, rating__exact_subsets=0, rating__support_plane_threshold=None,
        refine__icp=False, refine__top_k=2, refine__turn_by_colour=False, ppf__top_k=30, ppf__ref_step=20,
        sift__max_hypotheses=50, confidence__min_confidence=0.7, confidence__calibration="cal.json", seed=9)
    for name in COMMANDS + ("run_demo.py",):
        assert estimator_config(parse(name, ARGV, tmp_path)) == want, name
        assert estimator_config(parse(name, [], tmp_path)) == EstimatorConfig(), name


@pytest.mark.parametrize("argv", [["--align", "-1"], ["--exact-top", "x"], ["--refine-top-k", "0"],
                                  ["--method", "both+nothing"], ["--min-confidence", "1.5"], ["--seed", "-1"],
                                  ["--preset", "slow"], ["--ppf-ref-step", "0"]])
def test_a_bad_value_is_the_same_one_line_error_everywhere(capfd, argv):
    errors = {}
    for name in ("estimate", "bop"):
        capfd.readouterr()
        assert main([name, *argv]) == 2
        errors[name] = capfd.readouterr().err
    with pytest.raises(SystemExit) as e:
        parser_of("run_demo.py").parse_args(argv)
    assert e.value.code == 2
    errors["run_demo.py"] = capfd.readouterr().err
    stripped = set()
    for name, err in errors.items():
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"error: argument {argv[0]}"), (name, err)
        stripped.add(re.sub(r" \(see '[^']*'\)$", "", lines[0]))
    assert len(stripped) == 1, errors


PRESET_CLAIMS = {
    "fast": [("PPF top 50", "ppf.top_k", 50), ("every 10th reference point", "ppf.ref_step", 10),
             ("SIFT 300", "sift.max_hypotheses", 300), ("the fast ratings only", "rating.exact_top_n", 0),
             ("ICP on the best only", "refine.top_k", 1)],
    "paper": [("no alignment", "rating.align_iterations", 0), ("fast ratings", "rating.exact_top_n", 0),
              ("no support-plane", "rating.support_plane_threshold", None),
              ("or visibility rule", "rating.min_support", None), ("ICP on the best only", "refine.top_k", 1),
              ("no shape turns", "refine.turn_by_colour", False)],
}


@pytest.mark.parametrize("name", sorted(PRESET_CLAIMS))
def test_a_preset_changes_what_its_help_says_and_flags_change_the_preset(name, tmp_path):
    config, text = PRESETS[name]
    claims = PRESET_CLAIMS[name]
    assert all(phrase in text for phrase, _, _ in claims), text
    assert config.changes() == {path: value for _, path, value in claims}  # nothing else
    p = parser_of("estimate")
    assert name in " ".join(p._option_string_actions["--preset"].help.split())
    assert estimator_config(parse("bop", ["--preset", name], tmp_path)) == config
    given = parse("grasp", ["--preset", name, "--refine-top-k", "5", "--seed", "3"], tmp_path)
    assert estimator_config(given) == config.replace(refine__top_k=5, seed=3)  # a given flag wins, at any value
    assert PRESETS["default"][0] == EstimatorConfig()


def test_the_sections_carry_the_generators_defaults():
    from app.hypotheses.ppf import ppf_hypotheses
    from app.hypotheses.ppf_settings import PPFSettings
    from app.hypotheses.sift import sift_hypotheses

    ppf = {f.name: f.default for f in dataclasses.fields(PPFSettings) if f.name != "seed"}
    assert PPFConfig().settings() == ppf
    assert PPFConfig().top_k == inspect.signature(ppf_hypotheses).parameters["top_k"].default
    sig = inspect.signature(sift_hypotheses).parameters
    assert dataclasses.asdict(SiftConfig()) == {k: sig[k].default for k in dataclasses.asdict(SiftConfig())}


def test_configurations_are_frozen_and_replaced_by_path():
    c = EstimatorConfig()
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.refine.top_k = 1
    r = c.replace(refine__top_k=1, rating__exact_top_n=0, seed=4)
    assert (r.refine.top_k, r.rating.exact_top_n, r.seed, r.refine.icp) == (1, 0, 4, True)
    assert r.changes() == {"refine.top_k": 1, "rating.exact_top_n": 0, "seed": 4} and c == EstimatorConfig()
    assert c.replace(rating=RatingConfig(align_iterations=0)).rating.exact_top_n == 16


OLD_FLAT_DEFAULTS = {"ppf_top_k": 100, "sift_max": 1000, "free_space_threshold": 0.1, "support_plane_threshold": 0.05,
                     "turn_by_colour": True, "icp": True, "refine_top_k": 5, "align_iterations": 3, "exact_top_n": 16,
                     "exact_subsets": 4, "min_support": 0.025, "min_support_ratio": None, "min_confidence": 0.5,
                     "calibration": None, "instance_radius": 0.2, "seed": 0, "ppf_settings": {}}
"""`dataclasses.asdict(EstimatorConfig())` before the configuration had sections."""


def test_cache_keys_of_the_default_configuration_are_unchanged():
    from app.studies.hypothesis_cache import GENERATORS_VERSION, CachingGenerator

    # the calibration's evidence cache key: the old one, plus the refinement's choice by confidence
    # (twenty-third session; the generators' version in the key changed with it)
    assert legacy_dict(EstimatorConfig()) == {**OLD_FLAT_DEFAULTS, "by_confidence": True, "icp_method": "generalized"}
    assert legacy_dict(EstimatorConfig().replace(refine__icp_seen_points=True))["icp_seen_points"] is True  # added: in the key when set
    assert legacy_dict(EstimatorConfig().replace(refine__icp_method="generalized"))["icp_method"] == "generalized"
    frame = argparse.Namespace(scene_id=1, im_id=2)
    obj = argparse.Namespace(name="obj_000001")

    def old_key(settings, seed=0):
        # the key as first written, plus the generators' version (2: PPF's clustering changed,
        # docs/notes/speed.md; 3: PPF's scene normals and re-score; 4: the table band): sets made by older
        # generators are not replayed
        h = hashlib.sha1(f"{json.dumps(settings, sort_keys=True)}|{seed}|{GENERATORS_VERSION}".encode()).hexdigest()[:10]
        return (1, 2, "obj_000001", h)

    est = CachingGenerator()
    unversioned = hashlib.sha1(f"{json.dumps({'s': {}, 'k': 100}, sort_keys=True)}|0".encode()).hexdigest()[:10]
    assert GENERATORS_VERSION == 5 and est.key(frame, obj, "ppf", EstimatorConfig())[4] != unversioned
    assert est.key(frame, obj, "ppf", EstimatorConfig())[4] == old_key({"s": {}, "k": 100})[3]
    assert est.key(frame, obj, "sift", EstimatorConfig())[4] == old_key({"m": 1000})[3]
    sweep = EstimatorConfig(ppf=PPFConfig(ref_step=20))
    assert est.key(frame, obj, "ppf", sweep)[4] == old_key({"s": {"ref_step": 20}, "k": 100})[3]


def test_default_run_names_are_unchanged():
    """The names of the eleventh session's runs, plus the generators' version from 3 on (`.g3`, `.g4`, `.g5`:
    PPF's defaults changed, the same settings give other hypotheses) and the rated methods'
    turns version from 2 on (`.t2`: the colour test changed; `.t3`, the oracle's too: near turns; `.t4`: closed turns; `.t5`: twin turns; `.t6`: the colour window),
    and the refinement's ICP where it is not point-to-plane (`.igen`: generalized, the default
    since the twenty-eighth session): with point-to-plane every name is the one before."""
    from app.estimation.turns import TURNS_VERSION
    from app.hypotheses import GENERATORS_VERSION
    from app.studies.run_names import chooser_tag, run_name

    g = f".g{GENERATORS_VERSION}"
    assert GENERATORS_VERSION == 5 and TURNS_VERSION == 6
    # zephyr's refinement chooses by the shipped calibration (twenty-third session): the choice's
    # version (every candidate weighed, twenty-fourth) and the calibration's digest
    b = chooser_tag(EstimatorConfig(), "zephyr")
    assert b.startswith(".b2") and len(b) == 11 and chooser_tag(EstimatorConfig(), "handcrafted") == ""  # no fit
    assert chooser_tag(EstimatorConfig().replace(refine__by_confidence=False), "zephyr") == ""
    z = b + g

    want = {"ppf": "ppf" + g, "sift": "sift" + g, "ppf+zephyr": "ppf+zephyr.k5.a3.s5.t6.x16r4.wabc12345" + z,
            "sift+zephyr": "sift+zephyr.k5.a3.s5.t6.x16r4.wabc12345" + z,
            "both+zephyr": "both+zephyr.k5.a3.s5.t6.x16r4.wabc12345" + z, "both+handcrafted": "both+handcrafted.k5.a3.s5.t6" + g,
            "both+oracle": "both+oracle.a3.t6" + g, "ppf+oracle": "ppf+oracle.a3.t6" + g}
    p2l = EstimatorConfig().replace(refine__icp_method="point_to_plane")
    assert {m: run_name(m, p2l, "abc12345") for m in want} == want
    gen = {m: v.replace(".x16r4", ".x16r4.igen") if ".x16" in v else v.replace(".t6", ".t6.igen") if ".t6" in v
           else v.replace(g, ".igen" + g) for m, v in want.items()}
    assert {m: run_name(m, EstimatorConfig(), "abc12345") for m in want} == gen
    assert run_name("both+zephyr", EstimatorConfig().replace(refine__icp=False)).count(".i") == 0
    assert run_name("both+zephyr") == "both+zephyr.k5.a3.s5.t6.x16r4.igen" + z  # no weights file: no tag
    k1 = EstimatorConfig().replace(refine__top_k=1)  # the refinement ablation: nothing to choose among
    assert run_name("both+handcrafted", k1) == "both+handcrafted.k1.a3.s5.t6.igen" + g
    assert run_name("both+zephyr", k1, "abc12345") == "both+zephyr.k1.a3.s5.t6.x16r4.igen.wabc12345" + g
    for st, label in (({"ref_step": 20}, "ref_step20"), ({"ref_step": 10}, "ref_step10"), ({}, "default")):
        cfg = EstimatorConfig(ppf=PPFConfig(**st))  # the PPF sweep
        assert run_name("ppf", cfg, "abc12345", sweep=True) == f"ppf_{label}.igen" + g
        assert run_name("ppf+zephyr", cfg, "abc12345", sweep=True) == f"ppf+zephyr_{label}.k5.a3.s5.t6.x16r4.igen.wabc12345" + z
    off = EstimatorConfig().replace(rating__align_iterations=0, rating__exact_top_n=0, rating__support_plane_threshold=None,
                                    refine__turn_by_colour=False)
    assert run_name("both+zephyr", off) == "both+zephyr.k5.igen" + z and run_name("both+oracle", off) == "both+oracle.igen" + g


def test_other_settings_get_their_own_run_names():
    from app.studies.run_names import run_name

    fast = PRESETS["fast"][0]
    names = {run_name(m, fast) for m in ("ppf", "sift", "both+zephyr")}
    assert not names & {run_name(m) for m in ("ppf", "sift", "both+zephyr")}
    assert all(".c" in n for n in names)
    # a setting the method does not use leaves its name alone
    assert run_name("ppf", EstimatorConfig().replace(sift__max_hypotheses=10)) == run_name("ppf")
    assert run_name("both+handcrafted", EstimatorConfig().replace(rating__exact_top_n=4)) == run_name("both+handcrafted")
    seeded = run_name("ppf", EstimatorConfig().replace(seed=1))
    assert seeded.startswith("ppf.igen.c") and seeded != run_name("ppf", EstimatorConfig().replace(seed=2))
