"""`groundstation bench mutation`'s own logic, without running a mutant: the config and its checks,
the names and the seeded draw of the mutants, the annotations left out, and the refusals."""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

import pytest
from repo_paths import REPO_ROOT

from groundstation.bench.mutation import (
    MutationSetupError,
    annotation_spans,
    in_spans,
    load_plan,
    mutant_keys,
    run_bench_mutation,
    sample_rank,
)


@dataclass(frozen=True)
class Spec:
    """The fields of cosmic-ray's MutationSpec that the bench reads."""

    operator_name: str
    definition_name: str | None
    start_pos: tuple[int, int]
    occurrence: int


def test_the_shipped_config_names_seven_modules_their_tests_and_reasons():
    plan = load_plan(REPO_ROOT / "mutation.toml")
    assert [t.name for t in plan.targets] == ["position_smc", "position_kf", "thrust_map", "obstacles",
                                              "flight_state", "natnet_codec", "sim_commander"]
    for t in plan.targets:
        assert (REPO_ROOT / t.path).is_file(), t.path
        assert all((REPO_ROOT / f).is_file() for f in t.tests), t.tests
    assert (plan.sample, plan.seed) == (25, 20)
    assert all(len(reason) > 20 for reason in plan.equivalents.values())


@pytest.mark.parametrize(("text", "match"), [
    ("[cosmic-ray]\n", "no \\[mutation\\] table"),
    ("[mutation]\n", "no \\[\\[mutation.module\\]\\] entries"),
    ('[[mutation.module]]\nname = "a"\npath = "a.py"\n', "#1 needs a name, a path and a non-empty list"),
    ('[mutation]\nsample = 0\n[[mutation.module]]\nname = "a"\npath = "a.py"\ntests = ["t.py"]\n',
     "sample must be an integer >= 1"),
    ('[[mutation.module]]\nname = "a"\npath = "a.py"\ntests = ["t.py"]\n'
     '[[mutation.equivalent]]\nmodule = "b"\nkey = "k"\nreason = "r"\n', "a module out of \\['a'\\]"),
    ("[mutation\n", "mutation config"),
])
def test_a_bad_config_is_refused_naming_the_entry(tmp_path: Path, text: str, match: str):
    cfg = tmp_path / "mutation.toml"
    cfg.write_text(text, encoding="utf-8")
    with pytest.raises(MutationSetupError, match=match):
        load_plan(cfg)
    with pytest.raises(MutationSetupError, match="not found"):
        load_plan(tmp_path / "missing.toml")


def test_mutant_keys_survive_an_edit_elsewhere_and_tell_twins_apart():
    lines = ["x = a + b", "y = 1", "z = a + b"]
    specs = [Spec("core/Add_Sub", "f", (1, 6), 0), Spec("core/Number", "f", (2, 4), 0),
             Spec("core/Add_Sub", "f", (3, 6), 1)]
    keys = mutant_keys(specs, lines)
    assert keys == ["core/Add_Sub | f | x = a + b | 0", "core/Number | f | y = 1 | 0",
                    "core/Add_Sub | f | z = a + b | 0"]
    # two lines inserted above: the positions and occurrences move, the names do not
    moved = [Spec(s.operator_name, s.definition_name, (s.start_pos[0] + 2, s.start_pos[1]), s.occurrence)
             for s in specs]
    assert mutant_keys(moved, ["import os", "", *lines]) == keys
    # the same change twice on one line: told apart by their order in the line
    twins = [Spec("core/Add_Sub", None, (1, 10), 1), Spec("core/Add_Sub", None, (1, 4), 0)]
    assert mutant_keys(twins, ["w = a + b + c"]) == ["core/Add_Sub | <module> | w = a + b + c | 1",
                                                      "core/Add_Sub | <module> | w = a + b + c | 0"]


def test_the_draw_depends_on_the_seed_and_the_module_only():
    keys = [f"core/Number | f | x = {i} | 0" for i in range(50)]
    draw = sorted(keys, key=lambda k: sample_rank(20, "m", k))[:25]
    assert draw == sorted(keys, key=lambda k: sample_rank(20, "m", k))[:25]
    assert draw != sorted(keys, key=lambda k: sample_rank(21, "m", k))[:25]
    assert draw != sorted(keys, key=lambda k: sample_rank(20, "other", k))[:25]


def test_annotations_are_left_out_only_where_their_evaluation_is_postponed():
    body = ('def f(a: int | None, b: "str" = "é") -> float | None:\n'
            '    c: list[int] | None = None\n'
            '    return a | 1\n')
    spans = annotation_spans("from __future__ import annotations\n" + body)
    assert in_spans((2, 13), spans)  # the | of `int | None`
    # the return annotation `float | None`, columns 40-51 in characters after the two-byte "é"
    assert in_spans((2, 46), spans) and in_spans((2, 51), spans) and not in_spans((2, 52), spans)
    assert in_spans((3, 17), spans)  # the local variable's annotation
    assert not in_spans((4, 13), spans)  # `a | 1` is code
    assert annotation_spans(body) == []  # evaluated at definition time: every mutant is real


def test_unknown_modules_and_a_bad_sample_are_refused(capsys: pytest.CaptureFixture[str]):
    assert run_bench_mutation(modules=["position_smc", "warp_drive"]) == 2
    err = capsys.readouterr().err
    assert "unknown module(s) warp_drive" in err and "position_smc, position_kf" in err
    assert run_bench_mutation(sample=0) == 2
    assert "--sample must be >= 1, got 0" in capsys.readouterr().err
    assert run_bench_mutation(source=str(REPO_ROOT / "docs")) == 2
    assert "not a checkout" in capsys.readouterr().err


@pytest.mark.skipif(importlib.util.find_spec("cosmic_ray") is not None, reason="cosmic-ray is installed")
def test_without_cosmic_ray_the_bench_says_what_to_install(capsys: pytest.CaptureFixture[str]):
    assert run_bench_mutation(modules=["sim_commander"]) == 2
    assert "needs cosmic-ray 8.x: pip install -e '.[mutation]'" in capsys.readouterr().err


def test_an_equivalent_key_ending_in_a_star_names_every_variant_of_that_change(tmp_path: Path):
    cfg = tmp_path / "mutation.toml"
    cfg.write_text('[[mutation.module]]\nname = "m"\npath = "m.py"\ntests = ["t.py"]\n'
                   '[[mutation.equivalent]]\nmodule = "m"\nreason = "r"\n'
                   'key = "core/Number | f | x = [0, 1] | *"\n'
                   '[[mutation.equivalent]]\nmodule = "m"\nreason = "s"\n'
                   'key = "core/Add_Sub | f | y = a + b | 1"\n', encoding="utf-8")
    plan = load_plan(cfg)
    assert plan.equivalent("m", "core/Number | f | x = [0, 1] | 3") == "r"  # brackets are not a pattern
    assert plan.equivalent("m", "core/Add_Sub | f | y = a + b | 1") == "s"
    assert plan.equivalent("m", "core/Add_Sub | f | y = a + b | 0") is None  # an exact key is exact
    assert plan.equivalent("other", "core/Number | f | x = [0, 1] | 3") is None
