"""Tests for the course kit, make_assignment.py.

For every assignment: a student copy with it blanked must FAIL its own tests (`pytest -m NAME`, the
command a student runs) with NotImplementedError, and once solved they must PASS, even while the
assignments after it (in the order of POINTERS) are still blank. That is what makes an assignment
gradable: its marked tests really reach the blanked code, and only the code above it.

This file carries none of the assignment markers, on purpose: `pytest -m NAME` must never select it,
or the pytest runs below would start themselves again. make_assignment.py does not copy it either.
The subprocesses run only the marked tests (`-m`) and keep quiet (`-q`); the ladder below checks
every assignment blank and solved with one pytest run per assignment, two at a time, each a fork of one
interpreter that has imported torch and pytest already.
"""

import ast
import os
import subprocess
import sys

import pytest

import make_assignment
from make_assignment import BEGIN, END, END_TO_END, POINTERS, MarkerError, find_blocks, handout, marked_tests, scan

ROOT = make_assignment.ROOT
NAMES = list(POINTERS)
# Headless rendering, and one thread each: the test runs here are tiny and a second thread only spins.
ENV = dict(os.environ, MUJOCO_GL="egl", OMP_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")


def python(args, cwd=ROOT):
    """Run `python args...` in cwd; return (exit code, stdout + stderr)."""
    done = subprocess.run([sys.executable, *args], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=300)
    return done.returncode, done.stdout + done.stderr


def pytest_marked(expr, cwd):
    """The student's check: only the tests marked `expr`, quiet, stop at the first failure."""
    return python(["-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-m", expr], cwd)


def make_copy(names, out):
    """A student copy with `names` blanked, through the command line an instructor uses."""
    code, text = python(["make_assignment.py", *names, "--out", str(out)])
    assert code == 0, text
    return text


@pytest.fixture(scope="module")
def all_blanked(tmp_path_factory):
    """One student copy with every assignment blanked at once (the hardest case for imports)."""
    out = tmp_path_factory.mktemp("all") / "copy"
    make_copy(NAMES, out)
    return out


# ----------------------------------------------------------------------------------------------
# The assignments are gradable: red when blanked, green when solved, in the order of POINTERS
# ----------------------------------------------------------------------------------------------

def outcomes(junit_xml):
    """{(test file, test name without parameters): [outcome, ...]} from a pytest --junitxml report;
    an outcome is "passed", "skipped", or the failure / error message."""
    import xml.etree.ElementTree as ET
    out = {}
    for case in ET.parse(junit_xml).iter("testcase"):
        key = (case.get("classname").replace(".", "/") + ".py", case.get("name").split("[")[0])
        bad = [c for c in case if c.tag in ("failure", "error")]
        kind = (bad[0].get("message") or bad[0].tag) if bad else ("skipped" if case.find("skipped") is not None
                                                                    else "passed")
        out.setdefault(key, []).append(kind)
    return out


# The ladder's pytest runs start as forks of one interpreter that has imported what every run imports (torch,
# pytest, dm_control, cv2, and the torch._dynamo that the first optimiser pulls in: about half of a fresh run's
# time here), so each run pays only for importing its own copy's project files, afresh. It reads one run per line
# (directory, then pytest's arguments, tab-separated), keeps two going at a time (two cores), and exits when its
# input ends and the last run has.
RUNNER = """
import os, sys
import cv2, pytest, torch
from dm_control import suite
torch.optim.Adam([torch.zeros(1, requires_grad=True)])   # the first optimiser imports torch._dynamo (2 s)
running = set()
for line in sys.stdin:
    where, *args = line.rstrip("\\n").split("\\t")
    if len(running) == 2:
        running.discard(os.wait()[0])
    pid = os.fork()
    if pid == 0:                  # the run: in its copy's directory, importing that copy's files
        os.chdir(where)
        sys.path.insert(0, where)
        os._exit(int(pytest.main(args)))
    running.add(pid)
while running:
    running.discard(os.wait()[0])
"""


@pytest.fixture(scope="module")
def ladder(tmp_path_factory):
    """The kit solved in order: rung k is a student copy with NAMES[k:] blanked (the last rung is this
    repository, all solved). In rung k one pytest run selects the tests of NAMES[k - 1] (just solved:
    they must pass) and of NAMES[k] (still blank: they must fail). The runs start (through RUNNER) as soon
    as their copy is made. Returns {k: outcomes of rung k}."""
    import subprocess
    root = tmp_path_factory.mktemp("ladder")
    with open(root / "runner.err", "w") as err:    # a file, not a pipe: a full pipe would block the runs
        runner = subprocess.Popen([sys.executable, "-c", RUNNER], cwd=ROOT, env=ENV, text=True,
                                  stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=err)   # (its own copy)
    xml = lambda k: root / f"rung{k}.xml"
    try:
        for k in (len(NAMES), *range(len(NAMES))):      # the repository's own rung first: it needs no copy
            where_ = ROOT if k == len(NAMES) else root / f"rung{k}"
            if k < len(NAMES):
                report = make_copy(NAMES[k:], where_)
                assert f"cd {where_} && python -m pytest -m {NAMES[k]}" in report   # the script says how to check
            names = NAMES[max(k - 1, 0):k + 1]
            # only the files that hold those tests: collecting the others (and importing what they import,
            # bench.py) would take a fifth of each run and select nothing. A student runs `pytest -m NAME`
            # over every file; test_blanked_copy_still_imports_and_collects_every_test checks that every file
            # still collects in a blanked copy.
            files = sorted({rel for name in names for rel, _ in checks_of(name)})
            runner.stdin.write("\t".join([str(where_), "-q", "-p", "no:cacheprovider", "-m", " or ".join(names),
                                           f"--junitxml={xml(k)}", *files]) + "\n")
            runner.stdin.flush()
        runner.stdin.close()
        code = runner.wait(timeout=600)
    finally:
        runner.kill()
    errors = (root / "runner.err").read_text()
    assert code == 0, errors
    missing = [k for k in range(len(NAMES) + 1) if not xml(k).is_file()]
    assert not missing, (missing, errors)       # every run wrote its report, failing tests or not
    return {k: outcomes(xml(k)) for k in range(len(NAMES) + 1)}


def checks_of(name):
    """(test file, test name) of every test marked `name`."""
    return [(rel, test) for rel, test, _ in marked_tests(ROOT)[name]]


@pytest.mark.parametrize("k", range(len(NAMES)))
def test_solved_in_order_each_assignment_passes_while_the_later_ones_are_blank(ladder, k):
    # POINTERS is the order to do them in: with assignment k solved and every later one still blank,
    # k's tests pass: they use only code of the assignments above it (and code that is never blanked)
    results = ladder[k + 1]
    for key in checks_of(NAMES[k]):
        assert key in results and set(results[key]) <= {"passed", "skipped"}, (key, results.get(key))
        assert "passed" in results[key], key


@pytest.mark.parametrize("k", range(len(NAMES)))
def test_blanked_assignment_fails_its_tests(ladder, k):
    # every test of a blank assignment fails, and with the assignment's own NotImplementedError
    name, results = NAMES[k], ladder[k]
    message = f"NotImplementedError: {name}: see {POINTERS[name]} of the paper"
    for key in checks_of(name):
        assert key in results and "passed" not in results[key], (key, results.get(key))
        assert any(message in m for m in results[key] if m != "skipped"), (key, results[key])


def test_blanked_kit_fails_the_end_to_end_check(all_blanked):
    # the check a student runs after filling every blank: red while any blank is left
    code, text = pytest_marked("end_to_end", all_blanked)
    assert code == 1 and "NotImplementedError" in text, text


def test_every_equation_and_line_group_of_algorithm_1_has_an_assignment():
    pointers = " ".join(POINTERS.values())
    for eq in range(2, 9):   # Eq. 1 defines the action space; Eq. 2-8 are the method
        assert f"Eq. {eq}" in pointers or (eq in (3, 4) and "Eq. 3-4" in pointers), eq
    for lines in ("lines 8-15", "line 14", "lines 22-32"):   # imagination, selection, planning
        assert f"Algorithm 1 {lines}" in pointers, lines


# ----------------------------------------------------------------------------------------------
# The handout
# ----------------------------------------------------------------------------------------------

def test_copy_has_a_handout_of_the_chosen_assignments_only(tmp_path):
    out = tmp_path / "copy"
    make_copy(["imagine", "normal_kl"], out)
    text = (out / "HANDOUT.md").read_text(encoding="utf-8")
    assert "## imagine" in text and "## normal_kl" in text and "## diversity_loss" not in text
    assert text.index("## normal_kl") < text.index("## imagine")          # in the order of POINTERS
    for name in ("imagine", "normal_kl"):
        assert f"**In the paper:** {POINTERS[name]}." in text
        assert f"**Check your work:** `python -m pytest -m {name}`" in text
    assert "def normal_kl(mean1, std1, mean2, std2):" in text and "def imagine(self, wm, start, generator=None):" in text
    assert '        raise NotImplementedError("imagine: see Algorithm 1 lines 8-15, Section 3.3 of the paper")' in text
    assert "tests/test_focus.py::test_imagine_matches_a_literal_loop_over_starts_and_candidates" in text
    assert END_TO_END[0] in text and END_TO_END[1] in text


def test_handout_holds_each_blanked_functions_docstring_and_tests_verbatim():
    # generated from the source: every blanked function's docstring and every marked test is in it
    found = scan(ROOT)
    text = handout(found, NAMES)
    tests = marked_tests(ROOT)
    for rel, (lines, blocks, tree) in found.items():
        for name, b, _ in blocks:
            _, node = make_assignment.node_at(tree, b + 1)
            doc = node.body[0]
            if isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant):
                assert "".join(lines[doc.lineno - 1:doc.end_lineno]).rstrip("\n") in text, (rel, node.name)
    for name in NAMES:
        assert tests.get(name), f"no test carries the marker {name}"
        for rel, test, _ in tests[name]:
            assert f"`{rel}::{test}`" in text


def test_every_marked_test_says_what_it_checks():
    # the handout's "what the tests check" comes from each test's docstring or opening comments
    missing = [(m, test) for m, entries in marked_tests(ROOT).items() for _, test, text in entries if not text]
    assert not missing, missing


# ----------------------------------------------------------------------------------------------
# What a student copy contains
# ----------------------------------------------------------------------------------------------

def test_blanked_copy_holds_the_raise_line_and_not_the_body(all_blanked):
    solution = open(os.path.join(ROOT, "focus.py"), encoding="utf-8").read()
    student = (all_blanked / "focus.py").read_text(encoding="utf-8")
    body = "    selected_vs_not = u[:, None] * (1 - u[None])"   # a line of the diversity_loss solution
    assert body in solution and body not in student
    raise_line = '    raise NotImplementedError("diversity_loss: see Eq. 3, Section 3.3 of the paper")\n'
    assert (f"    {BEGIN} diversity_loss\n" + raise_line + f"    {END} diversity_loss\n") in student
    # every block of every file: exactly one raise line between the kept markers, at the body's indentation
    for rel, (lines, blocks, _) in scan(ROOT).items():
        copied = (all_blanked / rel).read_text(encoding="utf-8").splitlines(keepends=True)
        copied_blocks = find_blocks(rel, copied)
        assert [b[0] for b in copied_blocks] == [b[0] for b in blocks], rel
        for (name, b, e), (_, cb, ce) in zip(blocks, copied_blocks):
            assert ce == cb + 2, (rel, name)
            first = next(l for l in lines[b + 1:e] if l.strip())
            indent = first[:len(first) - len(first.lstrip())]
            assert copied[cb + 1] == f'{indent}raise NotImplementedError("{name}: see {POINTERS[name]} of the paper")\n'
        restored = list(copied)   # paste each solution back between its markers: the source comes back
        for (_, b, e), (_, cb, ce) in reversed(list(zip(blocks, copied_blocks))):
            restored[cb + 1:ce] = lines[b + 1:e]
        assert restored == lines, rel


def test_copy_holds_every_project_file_and_no_instructor_file(all_blanked):
    copied = sorted(os.path.relpath(os.path.join(d, n), all_blanked).replace(os.sep, "/")
                    for d, _, names in os.walk(all_blanked) for n in names)
    assert copied == sorted(make_assignment.project_files(ROOT) + ["HANDOUT.md"])
    for rel in ("envs.py", "train.py", "pytest.ini", "requirements.txt", "tests/conftest.py", "tests/test_focus.py"):
        assert rel in copied
    assert "make_assignment.py" not in copied and "tests/test_assignments.py" not in copied
    unmarked = [rel for rel in copied if rel not in scan(ROOT) and rel != "HANDOUT.md"]   # byte for byte
    for rel in unmarked:
        with open(os.path.join(ROOT, rel), "rb") as a, open(all_blanked / rel, "rb") as b:
            assert a.read() == b.read(), rel


def test_blanked_copy_still_imports_and_collects_every_test(all_blanked):
    code, text = python(["-c", "import world_model, focus, planner, train"], all_blanked)
    assert code == 0, text
    # collecting imports every test module: none may fail before a blanked function is called
    code, text = python(["-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider"], all_blanked)
    assert code == 0, text
    summary = text.strip().splitlines()[-1]   # "222 tests collected in 2.3s", or "..., 1 error in ..."
    assert " collected" in summary and "error" not in summary, text


# ----------------------------------------------------------------------------------------------
# The command line
# ----------------------------------------------------------------------------------------------

def test_list_shows_every_name_pointer_and_check():
    code, text = python(["make_assignment.py", "--list"])
    assert code == 0, text
    for name in NAMES:
        assert name in text and POINTERS[name] in text and f"python -m pytest -m {name}" in text
    assert "planner.py: SMCPlanner.act" in text and "world_model.py: symlog, symexp, twohot" in text


def test_unknown_name_exits_2_and_lists_the_valid_ones(tmp_path):
    code, text = python(["make_assignment.py", "diversity_loss", "no_such_thing", "--out", str(tmp_path / "x")])
    assert code == 2, text
    assert "no_such_thing" in text and all(name in text for name in NAMES), text
    assert not (tmp_path / "x").exists()


def test_non_empty_out_exits_2(tmp_path):
    (tmp_path / "keep.txt").write_text("mine")
    code, text = python(["make_assignment.py", "lambda_return", "--out", str(tmp_path)])
    assert code == 2, text
    assert os.listdir(tmp_path) == ["keep.txt"]   # nothing written


def test_markers_are_registered_in_pytest_ini():
    ini = open(os.path.join(ROOT, "pytest.ini"), encoding="utf-8").read()
    for name in NAMES:
        assert f"\n    {name}:" in ini, name


# ----------------------------------------------------------------------------------------------
# Broken markers fail loudly
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("lines, message", [
    ([f"{BEGIN} a\n", "x = 1\n"], "has no END"),
    (["x = 1\n", f"{END} a\n"], "without a BEGIN"),
    ([f"{BEGIN} a\n", f"{BEGIN} b\n", "x = 1\n", f"{END} b\n", f"{END} a\n"], "inside the block a"),
    ([f"{BEGIN} a\n", "x = 1\n", f"{END} b\n"], "closes the block a"),
    ([f"{BEGIN} a\n", "\n", f"{END} a\n"], "no body"),
    ([f"{BEGIN}\n", "x = 1\n", f"{END}\n"], "expected"),
])
def test_broken_markers_raise(lines, message):
    with pytest.raises(MarkerError, match=message):
        find_blocks("f.py", lines)


def test_marker_without_table_entry_is_an_error(tmp_path):
    (tmp_path / "new.py").write_text(f"def f():\n    {BEGIN} brand_new\n    return 1\n    {END} brand_new\n")
    with pytest.raises(MarkerError, match="brand_new"):
        scan(str(tmp_path))
