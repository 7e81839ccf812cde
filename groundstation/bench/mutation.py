"""``groundstation bench mutation``: how many seeded faults each core module's tests catch.

A mutant is the module with one small change (``<`` for ``<=``, ``+`` for ``-``, a constant moved,
a ``True`` for a ``False``, ...) made by cosmic-ray 8.x; it is *killed* when the module's tests fail
on it, *survived* when they all pass. The score is killed / mutants; without the equivalent mutants
(changes no test can see, listed with their reasons in ``mutation.toml`` and docs/MUTATION.md) it is
killed / (mutants - equivalent survivors).

cosmic-ray writes each mutant into the source file itself, so the run never touches the tree it is
given: it copies the checkout (tracked and untracked files alike, without .git, .venv or caches)
into a temporary folder, puts the copy first on PYTHONPATH (a checkout imports the installed names,
groundstation/__init__.py) and mutates only there. A seeded sample of each module's mutants is run
(``mutation.sample`` per module, ``mutation.seed``), one mutant at a time on one core, each against
that module's own tests only, with a timeout of ``max(timeout_floor_s, timeout_factor x`` the
unmutated run``)``. This is a developer's measurement, run outside CI (minutes per module); it needs
a source checkout (the tests) and the ``mutation`` extra (``pip install -e '.[mutation]'``).
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
import tomllib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

CONFIG_NAME = "mutation.toml"
COPY_IGNORED = (".git", ".venv", "__pycache__", "*.egg-info", "runs", "build", "dist", ".pytest_cache",
                ".ruff_cache", ".hypothesis", ".mypy_cache", "*.pyc")
"""What the working copy leaves out: version control, environments, caches (a stale .pyc could hide
a mutant: cosmic-ray runs the tests with PYTHONDONTWRITEBYTECODE) and flight logs."""
PYTEST_ARGS = ("-x", "-q", "-p", "no:cacheprovider", "-p", "no:randomly")
"""Stop at the first failing test (a killed mutant costs one failure), no cache written into the copy,
and the tests in file order."""


class MutationSetupError(ValueError):
    """The run cannot start: a missing checkout, tool, config entry or a failing unmutated run."""


@dataclass(frozen=True)
class MutationTarget:
    """One module to mutate and the tests run against its mutants (paths relative to the checkout)."""

    name: str
    path: str
    tests: tuple[str, ...]


@dataclass(frozen=True)
class MutationPlan:
    """``mutation.toml``: the modules, the sample, the timeouts and the accepted equivalent mutants."""

    targets: tuple[MutationTarget, ...]
    sample: int
    seed: int
    timeout_floor_s: float
    timeout_factor: float
    equivalents: dict[tuple[str, str], str]
    """(module, mutant key) → why no test can tell the mutant from the code. A key ending in ``*``
    names every mutant whose key starts with the rest (all the variants of one change on a line)."""

    def equivalent(self, module: str, key: str) -> str | None:
        """The reason ``key`` of ``module`` is listed as equivalent, or None."""
        reason = self.equivalents.get((module, key))
        if reason is not None:
            return reason
        return next((r for (m, k), r in self.equivalents.items()
                     if m == module and k.endswith("*") and key.startswith(k[:-1])), None)


@dataclass(frozen=True)
class MutantOutcome:
    """One mutant of the sample and what its module's tests did with it."""

    key: str
    line: int
    outcome: str
    """killed, timeout (counted as killed), survived, incompetent (the mutation could not run)."""
    equivalent: str | None
    diff: str


@dataclass
class ModuleScore:
    """One module's figures (``score`` over every mutant of the sample, ``score_wo_equivalent`` without
    the equivalent survivors)."""

    name: str
    path: str
    tests: list[str]
    mutants_total: int
    """The module's mutants outside annotations (the population of the draw)."""
    in_annotations: int
    """Mutants inside postponed annotations, never run (:func:`annotation_spans`)."""
    sampled: int
    killed: int = 0
    timeout: int = 0
    survived: int = 0
    equivalent: int = 0
    incompetent: int = 0
    baseline_s: float = 0.0
    unmutated: str = ""
    """pytest's closing line on the unmutated code (a skipped test kills nothing)."""
    timeout_s: float = 0.0
    wall_s: float = 0.0
    score: float | None = None
    score_wo_equivalent: float | None = None
    survivors: list[dict] = field(default_factory=list)
    listed_equivalent_killed: list[str] = field(default_factory=list)
    """Mutants listed as equivalent that a test killed: not equivalent, the list is out of date."""


# ------------------------------------------------------------------------------------------ config
def load_plan(path: Path) -> MutationPlan:
    """Read and check ``mutation.toml``; every fault names the entry and what was expected."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise MutationSetupError(f"mutation config {path} not found (expected {CONFIG_NAME} at the "
                                 "checkout's top)") from None
    except tomllib.TOMLDecodeError as exc:
        raise MutationSetupError(f"mutation config {path}: {exc}") from None
    m = data.get("mutation")
    if not isinstance(m, dict):
        raise MutationSetupError(f"mutation config {path}: no [mutation] table")
    targets = []
    for i, entry in enumerate(m.get("module", [])):
        name, src, tests = entry.get("name"), entry.get("path"), entry.get("tests")
        if not (isinstance(name, str) and isinstance(src, str) and isinstance(tests, list) and tests
                and all(isinstance(t, str) for t in tests)):
            raise MutationSetupError(f"mutation config {path}: [[mutation.module]] #{i + 1} needs a name, a "
                                     f"path and a non-empty list of tests, got {entry!r}")
        targets.append(MutationTarget(name, src, tuple(tests)))
    if not targets:
        raise MutationSetupError(f"mutation config {path}: no [[mutation.module]] entries")
    names = [t.name for t in targets]
    if len(set(names)) != len(names):
        raise MutationSetupError(f"mutation config {path}: module names repeat: {names}")
    equivalents: dict[tuple[str, str], str] = {}
    for entry in m.get("equivalent", []):
        module, key, reason = entry.get("module"), entry.get("key"), entry.get("reason")
        if module not in names or not isinstance(key, str) or not isinstance(reason, str) or not reason:
            raise MutationSetupError(f"mutation config {path}: [[mutation.equivalent]] needs a module out of "
                                     f"{names}, a key and a reason, got {entry!r}")
        equivalents[(module, key)] = reason
    sample, seed = m.get("sample", 25), m.get("seed", 0)
    floor, factor = m.get("timeout_floor_s", 20.0), m.get("timeout_factor", 4.0)
    if not (isinstance(sample, int) and sample >= 1 and isinstance(seed, int)):
        raise MutationSetupError(f"mutation config {path}: sample must be an integer >= 1 and seed an "
                                 f"integer, got sample={sample!r}, seed={seed!r}")
    if not (isinstance(floor, int | float) and floor > 0 and isinstance(factor, int | float) and factor >= 1):
        raise MutationSetupError(f"mutation config {path}: timeout_floor_s must be > 0 and timeout_factor "
                                 f">= 1, got {floor!r}, {factor!r}")
    return MutationPlan(tuple(targets), sample, seed, float(floor), float(factor), equivalents)


# ---------------------------------------------------------------------------------------- sampling
def mutant_keys(specs: Sequence, source_lines: Sequence[str]) -> list[str]:
    """A name for each mutation that survives edits elsewhere in the module: operator | function |
    the mutated line's text | index among the same (operator, function, line) in source order."""
    base = []
    for spec in specs:
        line = spec.start_pos[0]
        text = source_lines[line - 1].strip() if 0 < line <= len(source_lines) else "?"
        base.append(f"{spec.operator_name} | {spec.definition_name or '<module>'} | {text}")
    order = sorted(range(len(specs)), key=lambda i: (base[i], specs[i].start_pos, specs[i].occurrence))
    keys = [""] * len(specs)
    seen: dict[str, int] = {}
    for i in order:
        k = seen.get(base[i], 0)
        seen[base[i]] = k + 1
        keys[i] = f"{base[i]} | {k}"
    return keys


def annotation_spans(source: str) -> list[tuple[tuple[int, int], tuple[int, int]]]:
    """Where the annotations are, as ((line, column), (line, column)) in characters, when the module
    postpones their evaluation (``from __future__ import annotations``, PEP 563): there a mutant
    inside one (``float | None`` to ``float << None``) is never run, equivalent by construction, and
    is left out of the mutants the sample is drawn from. Without that import: none (an annotation is
    evaluated at definition time, so its mutant is a real one)."""
    tree = ast.parse(source)
    if not any(isinstance(node, ast.ImportFrom) and node.module == "__future__"
               and any(alias.name == "annotations" for alias in node.names) for node in tree.body):
        return []
    lines = source.splitlines()

    def char_col(line: int, byte_col: int) -> int:  # ast counts UTF-8 bytes, cosmic-ray characters
        return len(lines[line - 1].encode("utf-8")[:byte_col].decode("utf-8", errors="replace"))

    spans = []
    for node in ast.walk(tree):
        found: list[ast.expr | None] = []
        if isinstance(node, ast.arg):
            found.append(node.annotation)
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            found.append(node.returns)
        elif isinstance(node, ast.AnnAssign):
            found.append(node.annotation)
        for a in found:
            if a is not None and a.end_lineno is not None and a.end_col_offset is not None:
                spans.append(((a.lineno, char_col(a.lineno, a.col_offset)),
                              (a.end_lineno, char_col(a.end_lineno, a.end_col_offset))))
    return spans


def in_spans(start: tuple[int, int], spans: Sequence[tuple[tuple[int, int], tuple[int, int]]]) -> bool:
    return any(lo <= tuple(start) < hi for lo, hi in spans)


def sample_rank(seed: int, module: str, key: str) -> str:
    """The draw: the ``sample`` mutants of a module with the smallest hash of (seed, module, key)."""
    return hashlib.sha256(f"{seed}\x00{module}\x00{key}".encode()).hexdigest()


# -------------------------------------------------------------------------------------- running
def find_checkout() -> Path:
    """The source checkout this package runs from (tests/ beside groundstation/)."""
    top = Path(__file__).resolve().parents[2]
    if not ((top / "tests").is_dir() and (top / "groundstation").is_dir()):
        raise MutationSetupError(f"bench mutation needs a source checkout (tests/ beside groundstation/), "
                                 f"found none at {top}: run it from a clone (pip install -e "
                                 "'.[mutation]') or pass --source CHECKOUT")
    return top


def copy_tree(source: Path, dest: Path) -> Path:
    """Copy the checkout to ``dest/repo``; the read-only shared/ folder beside it (the NatNet captures
    the codec's tests read, tests/repo_paths.py) is linked beside the copy."""
    repo = dest / "repo"
    shutil.copytree(source, repo, ignore=shutil.ignore_patterns(*COPY_IGNORED), symlinks=True)
    shared = source.parent / "shared"
    if shared.is_dir():
        (dest / "shared").symlink_to(shared.resolve(), target_is_directory=True)
    return repo


def _env(repo: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(repo) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def _cosmic_ray(args: list[str], repo: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", "import sys; from cosmic_ray.cli import main; sys.exit(main())", *args]
    return subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, check=False)


def _toml_str(s: str) -> str:
    return json.dumps(s)  # a JSON string is a valid TOML basic string


def _say(*parts: object, file=None) -> None:
    """Print and flush: a run takes minutes, and its progress should show when stdout is a file."""
    print(*parts, file=file, flush=True)


def run_module(plan: MutationPlan, target: MutationTarget, repo: Path, work: Path,
               log=_say) -> ModuleScore:
    """Sample, run and score one module's mutants in the copy ``repo``."""
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome, WorkResult

    for rel in (target.path, *target.tests):
        if not (repo / rel).exists():
            raise MutationSetupError(f"module {target.name}: {rel} not found in the checkout")
    env = _env(repo)
    test_cmd = [sys.executable, "-m", "pytest", *PYTEST_ARGS, *target.tests]
    t0 = time.perf_counter()
    base = subprocess.run(test_cmd, cwd=repo, env=env, capture_output=True, text=True, check=False)
    baseline_s = time.perf_counter() - t0
    if base.returncode != 0:
        tail = "\n".join(base.stdout.splitlines()[-15:])
        raise MutationSetupError(f"module {target.name}: its tests fail on the unmutated code (exit "
                                 f"{base.returncode}), so no mutant can be judged:\n{tail}")
    timeout_s = max(plan.timeout_floor_s, plan.timeout_factor * baseline_s)
    # pytest's closing line ("54 passed, 47 skipped in 1.83s"): skipped tests kill no mutant
    summary = next((ln.strip("= ") for ln in reversed(base.stdout.splitlines()) if " passed" in ln), "")

    cfg = work / f"{target.name}.toml"
    lines = [
        "[cosmic-ray]",
        f"module-path = {_toml_str(target.path)}",
        f"timeout = {timeout_s:.1f}",
        "excluded-modules = []",
        f"test-command = {_toml_str(shlex.join(test_cmd))}",  # cosmic-ray shlex-splits it
        "[cosmic-ray.distributor]",
        'name = "local"',
    ]
    cfg.write_text("\n".join(lines) + "\n", encoding="utf-8")
    session = work / f"{target.name}.sqlite"
    init = _cosmic_ray(["init", str(cfg), str(session)], repo, env)
    if init.returncode != 0:
        raise MutationSetupError(f"module {target.name}: cosmic-ray init failed: "
                                 f"{init.stderr.strip()[-800:]}")

    source = (repo / target.path).read_text(encoding="utf-8")
    source_lines = source.splitlines()
    spans = annotation_spans(source)
    with use_db(str(session), mode=WorkDB.Mode.open) as db:
        every = list(db.work_items)
        items = [it for it in every if not in_spans(it.mutations[0].start_pos, spans)]
        keys = mutant_keys([it.mutations[0] for it in items], source_lines)
        ranked = sorted(zip(items, keys, strict=True),
                        key=lambda p: sample_rank(plan.seed, target.name, p[1]))
        chosen = ranked[: plan.sample]
        key_of = {it.job_id: k for it, k in chosen}
        chosen_ids = set(key_of)
        skipped = [it.job_id for it in every if it.job_id not in chosen_ids]
        if skipped:
            db.set_multiple_results(skipped, WorkResult(output="not in the sample",
                                                        worker_outcome=WorkerOutcome.SKIPPED))
    score = ModuleScore(target.name, target.path, list(target.tests), mutants_total=len(items),
                        in_annotations=len(every) - len(items), sampled=len(chosen),
                        baseline_s=round(baseline_s, 2), timeout_s=round(timeout_s, 1), unmutated=summary)
    log(f"{target.name}: {len(chosen)} of {len(items)} mutants ({score.in_annotations} more in annotations, "
        f"not run); unmutated: {summary}; timeout {timeout_s:.0f} s")
    t0 = time.perf_counter()
    run = _cosmic_ray(["exec", str(cfg), str(session)], repo, env)
    score.wall_s = round(time.perf_counter() - t0, 1)
    if run.returncode != 0:
        raise MutationSetupError(f"module {target.name}: cosmic-ray exec failed: {run.stderr.strip()[-800:]}")
    # cosmic-ray restores each file after its mutant; a copy that differs now would score the rest wrong
    if (repo / target.path).read_text(encoding="utf-8").splitlines() != source_lines:
        raise MutationSetupError(f"module {target.name}: {target.path} was not restored after the run")

    outcomes: list[MutantOutcome] = []
    with use_db(str(session), mode=WorkDB.Mode.open) as db:
        for item, result in db.completed_work_items:
            key = key_of.get(item.job_id)
            if key is None:
                continue
            if result.worker_outcome is not WorkerOutcome.NORMAL:
                outcome = "incompetent"
            elif result.test_outcome is TestOutcome.SURVIVED:
                outcome = "survived"
            elif result.test_outcome is TestOutcome.KILLED:
                outcome = "timeout" if (result.output or "").strip() == "timeout" else "killed"
            else:
                outcome = "incompetent"
            equivalent = plan.equivalent(target.name, key)
            outcomes.append(MutantOutcome(key, item.mutations[0].start_pos[0], outcome, equivalent,
                                          result.diff or ""))
    for o in sorted(outcomes, key=lambda o: (o.line, o.key)):
        if o.outcome == "killed":
            score.killed += 1
        elif o.outcome == "timeout":
            score.timeout += 1
        elif o.outcome == "incompetent":
            score.incompetent += 1
        elif o.equivalent is not None:
            score.equivalent += 1
        else:
            score.survived += 1
            score.survivors.append({"key": o.key, "line": o.line, "diff": o.diff})
        if o.equivalent is not None and o.outcome in ("killed", "timeout"):
            score.listed_equivalent_killed.append(o.key)
    judged = score.killed + score.timeout + score.survived + score.equivalent
    if judged:
        score.score = round((score.killed + score.timeout) / judged, 3)
        score.score_wo_equivalent = round((score.killed + score.timeout) / (judged - score.equivalent), 3) \
            if judged > score.equivalent else None
    return score


def format_table(scores: Sequence[ModuleScore]) -> str:
    head = f"{'module':<14}{'mutants':>8}{'sample':>7}{'killed':>7}{'t/o':>5}{'surv':>6}{'equiv':>6}" \
           f"{'score':>8}{'w/o eq':>8}{'wall s':>8}"
    rows = [head]
    for s in scores:
        pct = "   -   " if s.score is None else f"{100 * s.score:6.1f}%"
        pct2 = "   -   " if s.score_wo_equivalent is None else f"{100 * s.score_wo_equivalent:6.1f}%"
        rows.append(f"{s.name:<14}{s.mutants_total:>8}{s.sampled:>7}{s.killed:>7}{s.timeout:>5}{s.survived:>6}"
                    f"{s.equivalent:>6} {pct} {pct2}{s.wall_s:>8.0f}")
    killed = sum(s.killed + s.timeout for s in scores)
    judged = sum(s.killed + s.timeout + s.survived + s.equivalent for s in scores)
    equiv = sum(s.equivalent for s in scores)
    if judged:
        rows.append(f"{'all':<14}{sum(s.mutants_total for s in scores):>8}{sum(s.sampled for s in scores):>7}"
                    f"{sum(s.killed for s in scores):>7}{sum(s.timeout for s in scores):>5}"
                    f"{sum(s.survived for s in scores):>6}{equiv:>6} {100 * killed / judged:6.1f}% "
                    f"{100 * killed / max(judged - equiv, 1):6.1f}%{sum(s.wall_s for s in scores):>8.0f}")
    return "\n".join(rows)


def run_bench_mutation(json_path: str | None = None, modules: Sequence[str] | None = None,
                       sample: int | None = None, seed: int | None = None, source: str | None = None,
                       config: str | None = None, keep: bool = False, survivors: bool = False) -> int:
    """Run the sample of every module (or of ``modules``) and print the table; 0 when every module ran,
    1 when one could not (its reason is printed), 2 for a bad request."""
    try:
        src = Path(source).resolve() if source else find_checkout()
        if not src.is_dir():
            raise MutationSetupError(f"--source {source}: does not exist (expected a checkout's folder)")
        if not (src / "tests").is_dir():
            raise MutationSetupError(f"--source {src}: not a checkout (no tests/ folder)")
        plan = load_plan(Path(config) if config else src / CONFIG_NAME)
        if sample is not None or seed is not None:
            if sample is not None and sample < 1:
                raise MutationSetupError(f"--sample must be >= 1, got {sample}")
            plan = replace(plan, sample=plan.sample if sample is None else sample,
                           seed=plan.seed if seed is None else seed)
        targets = plan.targets
        if modules:
            known = {t.name: t for t in plan.targets}
            unknown = [m for m in modules if m not in known]
            if unknown:
                raise MutationSetupError(f"unknown module(s) {', '.join(unknown)}; expected any of "
                                         f"{', '.join(known)}")
            targets = tuple(known[m] for m in modules)
        try:
            import cosmic_ray  # noqa: F401
        except ImportError:
            raise MutationSetupError("bench mutation needs cosmic-ray 8.x: pip install -e '.[mutation]'") \
                from None
    except MutationSetupError as exc:
        _say(f"bench mutation: {exc}", file=sys.stderr)
        return 2

    from importlib.metadata import version

    work = Path(tempfile.mkdtemp(prefix="gs-mutation-"))
    status = 0
    scores: list[ModuleScore] = []
    try:
        repo = copy_tree(src, work)
        _say(f"mutating a copy of {src} in {repo} (cosmic-ray {version('cosmic-ray')}, sample {plan.sample} "
              f"per module, seed {plan.seed})")
        for target in targets:
            try:
                s = run_module(plan, target, repo, work)
            except MutationSetupError as exc:
                _say(f"bench mutation: {exc}", file=sys.stderr)
                status = 1
                continue
            scores.append(s)
            _say(f"  killed {s.killed + s.timeout} ({s.timeout} by timeout), survived {s.survived}, "
                  f"equivalent {s.equivalent}, incompetent {s.incompetent}, {s.wall_s:.0f} s")
            for k in s.listed_equivalent_killed:
                _say(f"  listed as equivalent but killed (remove it from {CONFIG_NAME}): {k}")
            if survivors:
                for surv in s.survivors:
                    changed = [ln for ln in surv["diff"].splitlines()
                               if ln.startswith(("+", "-")) and not ln.startswith(("+++", "---"))]
                    _say(f"  survived: {surv['key']}\n" + "\n".join("    " + ln for ln in changed))
    finally:
        if keep:
            _say(f"working copy and sessions kept in {work}")
        else:
            shutil.rmtree(work, ignore_errors=True)
    _say(format_table(scores))
    if json_path:
        out = {"tool": f"cosmic-ray {version('cosmic-ray')}", "sample": plan.sample, "seed": plan.seed,
               "source": str(src), "modules": [asdict(s) for s in scores]}
        Path(json_path).write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
        _say(f"wrote {json_path}")
    return status
