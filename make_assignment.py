"""Make a student copy of this project with some equations blanked out (the course kit).

How an instructor uses it:

    python make_assignment.py --list                                # the assignments, their paper pointers and tests
    python make_assignment.py diversity_loss consistency_loss --out ../hw3   # the copy, with ../hw3/HANDOUT.md
    cd ../hw3 && python -m pytest -m diversity_loss                 # what a student runs: red until solved

In the source, the body of each equation sits between two marker comments:

    def diversity_loss(mean, std, u):  # Eq. 3
        '''docstring with the equation'''
        # BEGIN ASSIGNMENT diversity_loss
        ... the solution ...
        # END ASSIGNMENT diversity_loss

In the copy, the lines strictly between the markers become one line,
`raise NotImplementedError("diversity_loss: see Eq. 3, Section 3.3 of the paper")`, at the indentation of
the first body line. The markers stay, so that a solution can be pasted back between them. A function
raises only when it is called: the copy still imports, and every test that does not reach a blanked
function still passes. One name may mark several blocks (symlog_twohot: symlog, symexp, twohot).
The tests of an assignment carry the pytest marker of the same name (registered in pytest.ini).

HANDOUT.md (written into every copy) is generated from the source: per assignment, its paper pointer,
the signature and docstring of each blanked function, the code and comments just above a block that
sits inside a longer body, and the docstring (or opening comments) of every test that carries its marker.

Adding an assignment: put the markers around a body, add a line to POINTERS below (at the place in the
order where its tests need only the assignments above it), register the marker in pytest.ini, and mark
the tests that check it, each with a docstring that says what it checks. The script refuses to run
while the markers and POINTERS disagree. The copy gets every project file except this script and
tests/test_assignments.py (both are for the instructor), and leaves out caches, virtual environments,
runs/, logs/ and results/. Exit codes: 2 for a wrong command line, 1 for broken markers in the source.
"""
import argparse
import ast
import os
import shutil
import sys

ROOT = os.path.dirname(os.path.abspath(__file__))
BEGIN, END = "# BEGIN ASSIGNMENT", "# END ASSIGNMENT"

# Where the paper (or DreamerV3) states each equation. It becomes the NotImplementedError message.
# The order is the order to do them in: the tests of each use only the code of those above it (and
# the code that is never blanked), so a student who fills them in top to bottom is never blocked.
POINTERS = {
    "symlog_twohot": "DreamerV3 symlog / two-hot, Appendix A",
    "rssm_step": "Eq. 7, Appendix A",
    "kl_losses": "Eq. 8, Appendix A",
    "world_model_loss": "Eq. 8, Appendix A",
    "straight_through": "Eq. 2 and Section 3.3",
    "preference_policy": "Eq. 2, Section 3.2",
    "normal_kl": "Eq. 3-4, Section 3.3",
    "diversity_loss": "Eq. 3, Section 3.3",
    "consistency_loss": "Eq. 4, Section 3.3",
    "select_best": "Algorithm 1 line 14, Section 3.3",
    "imagine": "Algorithm 1 lines 8-15, Section 3.3",
    "lambda_return": "Eq. 5, Section 3.3",
    "actor_loss": "Eq. 5, Section 3.3",
    "critic_loss": "Eq. 5, Section 3.3",
    "smc_log_weights": "Eq. 6, Section 3.4",
    "smc_planning": "Eq. 6 and Algorithm 1 lines 22-32, Section 3.4",
    "c51_projection": "FastTD3's distributional critic (C51), Section 4.4 and Appendix C.5",
    "td3_focus_actor_loss": "Eq. 3-4 on FastTD3's policy loss, Appendix C.5",
}
INSTRUCTOR_ONLY = {"make_assignment.py", "tests/test_assignments.py"}   # never copied, never scanned
SKIP_DIRS = {"venv", "runs", "results", "logs", "__pycache__"}   # plus every hidden folder except .ci (CI script)


class MarkerError(Exception):
    """The markers in the source are broken: the instructor has to fix the source, not the command."""


def project_files(root=ROOT):
    """Paths (relative, with '/') of all files a student copy gets, sorted."""
    files = []
    for folder, dirs, names in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d not in SKIP_DIRS and (d == ".ci" or not d.startswith(".")))
        for n in sorted(names):
            rel = os.path.relpath(os.path.join(folder, n), root).replace(os.sep, "/")
            if rel not in INSTRUCTOR_ONLY and not n.endswith(".pyc"):
                files.append(rel)
    return files


def find_blocks(rel, lines):
    """The marker pairs of one file as [(name, begin, end)], 0-based indices of the marker lines."""
    blocks, open_ = [], None
    for i, line in enumerate(lines):
        text = line.strip()
        kind = BEGIN if text.startswith(BEGIN) else END if text.startswith(END) else None
        if kind is None:
            continue
        name, where = text[len(kind):].strip(), f"{rel}:{i + 1}"
        if not name.isidentifier():
            raise MarkerError(f"{where}: expected '{kind} <name>', got {text!r}")
        if kind == BEGIN:
            if open_:   # one block at a time: a nested block would be blanked twice
                raise MarkerError(f"{where}: BEGIN {name} inside the block {open_[0]} opened at line {open_[1] + 1}")
            open_ = (name, i)
        elif open_ is None:
            raise MarkerError(f"{where}: END {name} without a BEGIN")
        elif open_[0] != name:
            raise MarkerError(f"{where}: END {name} closes the block {open_[0]} opened at line {open_[1] + 1}")
        elif not any(l.strip() for l in lines[open_[1] + 1:i]):
            raise MarkerError(f"{where}: the block {name} has no body to blank")
        else:
            blocks.append((name, open_[1], i))
            open_ = None
    if open_:
        raise MarkerError(f"{rel}:{open_[1] + 1}: BEGIN {open_[0]} has no END")
    return blocks


def node_at(tree, lineno):
    """(qualified name, node) of the innermost def around a 1-based line, e.g. ('SMCPlanner.act', <def>)."""
    node, names = tree, []
    while True:
        inner = [c for c in ast.iter_child_nodes(node) if isinstance(c, (ast.FunctionDef, ast.ClassDef))
                 and c.lineno <= lineno <= c.end_lineno]
        if not inner:
            return ".".join(names) or "(module level)", node
        node = inner[0]
        names.append(node.name)


def function_at(tree, lineno):
    """Qualified name of the innermost def around a 1-based line, e.g. 'SMCPlanner.act'."""
    return node_at(tree, lineno)[0]


def scan(root=ROOT):
    """{path: (lines, blocks, tree)} of the .py files with markers, after checking them against POINTERS."""
    found = {}
    for rel in project_files(root):
        if rel.endswith(".py"):
            with open(os.path.join(root, rel), encoding="utf-8") as f:
                lines = f.read().splitlines(keepends=True)
            blocks = find_blocks(rel, lines)
            if blocks:
                found[rel] = (lines, blocks, ast.parse("".join(lines), rel))
    names = {b[0] for _, blocks, _ in found.values() for b in blocks}
    if names != set(POINTERS):   # a marker without a table entry (or the reverse) must not pass silently
        raise MarkerError(f"markers in the source and POINTERS in make_assignment.py disagree: only in the "
                          f"source {sorted(names - set(POINTERS))}, only in POINTERS {sorted(set(POINTERS) - names)}; "
                          f"every marker name needs one POINTERS entry")
    bad = [n for n, p in POINTERS.items() if '"' in p or "\\" in p]   # they go inside "..." in the copy
    if bad:
        raise MarkerError(f"POINTERS of {bad} contain a quote or a backslash")
    return found


def where(found, name):
    """'file: function, function' for every block of one assignment."""
    return "; ".join(f"{rel}: " + ", ".join(function_at(tree, b + 1) for n, b, _ in blocks if n == name)
                     for rel, (_, blocks, tree) in found.items() if any(n == name for n, _, _ in blocks))


# ----------------------------------------------------------------------------------------------
# The handout: written from the source's docstrings and the tests' own descriptions, so it cannot drift
# ----------------------------------------------------------------------------------------------

END_TO_END = ("python -m pytest -m end_to_end",                                  # a small model, 400 frames
              "python train.py --task cartpole_balance --config tiny --steps 4000 --prefill 1000"  # the tiny preset
              " --logdir runs/check")


def marked_tests(root=ROOT):
    """{marker: [(path, test name, description)]} of the test functions in tests/ and their markers.

    The description is the first paragraph of the test's docstring, or else its leading comment lines.
    """
    out = {}
    for rel in project_files(root):
        if not (rel.startswith("tests/") and rel.endswith(".py")):
            continue
        with open(os.path.join(root, rel), encoding="utf-8") as f:
            lines = f.read().splitlines()
        for node in ast.parse("\n".join(lines), rel).body:
            if not (isinstance(node, ast.FunctionDef) and node.name.startswith("test_")):
                continue
            marks = [d.attr for d in node.decorator_list   # @pytest.mark.NAME, not @pytest.mark.parametrize(...)
                     if isinstance(d, ast.Attribute) and isinstance(d.value, ast.Attribute) and d.value.attr == "mark"]
            doc = ast.get_docstring(node)
            if doc:
                text = doc.split("\n\n")[0]
            else:   # the comment lines that open the body, above its first statement
                first = node.body[0].lineno - 1              # 0-based index of the first statement
                start = first
                while lines[start - 1].strip().startswith("#"):
                    start -= 1
                text = " ".join(l.strip().lstrip("#").strip() for l in lines[start:first])
            for m in marks:
                out.setdefault(m, []).append((rel, node.name, " ".join(text.split())))
    return out


def handout(found, names, tests=None):
    """HANDOUT.md for a student copy: per assignment, what to write (the signatures and docstrings
    of the blanked functions: the equation, the shapes), the paper pointer, what the tests check,
    and the command that checks the work; at the end, the end-to-end check."""
    tests = marked_tests() if tests is None else tests
    out = ["# Handout", "",
           "Each section is one assignment. In each function it names, replace the `raise NotImplementedError(...)`",
           "line between `# BEGIN ASSIGNMENT <name>` and `# END ASSIGNMENT <name>` with your code, and keep the",
           "markers. The docstring and the comments above the markers are the specification; read the paper",
           "pointer first. `...` stands for code of the file that is not part of the assignment.",
           "The assignments are in the order to do them in: the tests of each use only code of the ones above it.", ""]
    for name in names:
        out += [f"## {name}", "", f"**In the paper:** {POINTERS[name]}.", "",
                f"**Blanked:** {where(found, name)}.", ""]
        for rel, (lines, blocks, tree) in found.items():
            for n, b, e in blocks:
                if n != name:
                    continue
                qual, node = node_at(tree, b + 1)
                body = node.body[0]                                   # the docstring, if there is one
                has_doc = ast.get_docstring(node) is not None
                first = lines[body.lineno - 1]
                indent = first[:len(first) - len(first.lstrip())]
                out += [f"### `{rel}`: `{qual}`", "", "```python"]
                out += [l.rstrip("\n") for l in lines[node.lineno - 1:body.lineno - 1]]      # the def line(s)
                if has_doc:
                    out += [l.rstrip("\n") for l in lines[body.lineno - 1:body.end_lineno]]  # the specification
                context, i = [], b - 1   # comment lines right above BEGIN: what a block inside a body must set
                while lines[i].strip().startswith("#"):
                    context.insert(0, lines[i].rstrip("\n"))
                    i -= 1
                before = lines[body.end_lineno if has_doc else body.lineno - 1:i + 1]
                if any(l.strip() for l in before):   # code between the docstring and the block: the names it sets
                    out += ([l.rstrip("\n") for l in before] if len(before) <= 15 else [indent + "..."])
                out += context + [l.rstrip("\n") for l in blank(lines[b:e + 1], [(n, 0, e - b)], [n])]
                if e + 1 < node.end_lineno:
                    out.append(indent + "...")
                out += ["```", ""]
        out += ["**What the tests check:**", ""]
        out += [f"- `{rel}::{test}`: {text}" if text else f"- `{rel}::{test}`" for rel, test, text in tests.get(name, [])]
        out += ["", f"**Check your work:** `python -m pytest -m {name}`", ""]
    out += ["## When every blank is filled", "",
            f"`{END_TO_END[0]}` trains the whole agent for 400 frames with a small model, then evaluates and",
            f"plots it. `{END_TO_END[1]}` is the real tiny preset on a short budget: it should",
            "finish without an error and write its plots and checkpoint to `runs/check/` (the README says how long it",
            "takes).", ""]
    return "\n".join(out)


def blank(lines, blocks, chosen):
    """The file's lines with each chosen block's body replaced by one `raise NotImplementedError(...)`."""
    out = list(lines)
    for name, b, e in reversed(blocks):   # from the bottom up, so the indices above stay valid
        if name in chosen:
            body = [l for l in out[b + 1:e] if l.strip()]
            indent = body[0][:len(body[0]) - len(body[0].lstrip())]
            message = f"{name}: see {POINTERS[name]} of the paper"
            out[b + 1:e] = [f'{indent}raise NotImplementedError("{message}")\n']
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("names", nargs="*", help="assignments to blank (see --list)")
    parser.add_argument("--out", help="folder for the student copy; must not exist, or be empty")
    parser.add_argument("--list", action="store_true", help="list the assignments and exit")
    args = parser.parse_args(argv)
    try:
        found = scan()
    except MarkerError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    if args.list:
        for name in POINTERS:
            print(f"{name:18s} {POINTERS[name]}\n{'':18s} blanks: {where(found, name)}\n"
                  f"{'':18s} check:  python -m pytest -m {name}")
        return 0
    unknown = [n for n in args.names if n not in POINTERS]
    if unknown:   # parser.error prints the usage and exits with code 2
        parser.error(f"unknown assignment(s) {', '.join(unknown)}; valid names: {', '.join(POINTERS)}")
    if not args.names or not args.out:
        parser.error(f"give one or more names and --out DIR (or --list); valid names: {', '.join(POINTERS)}")
    out = os.path.abspath(args.out)
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        parser.error(f"--out {args.out} exists and is not an empty folder")
    if out == ROOT or out.startswith(ROOT + os.sep):   # `pytest` in the project would collect the copy's tests
        parser.error(f"--out {args.out} is inside the project; choose a folder outside {ROOT}")
    chosen = [n for n in POINTERS if n in args.names]   # table order, no duplicates

    # Blank everything first and check that it compiles, so that an error leaves no half-written copy.
    blanked = {rel: "".join(blank(lines, blocks, chosen)) for rel, (lines, blocks, _) in found.items()}
    for rel, text in blanked.items():
        compile(text, rel, "exec")   # the copy must still import: fail here, not in a student's hands
    for rel in project_files():
        dest = os.path.join(out, rel)
        os.makedirs(os.path.dirname(dest), exist_ok=True)
        if rel in blanked:
            with open(dest, "w", encoding="utf-8") as f:
                f.write(blanked[rel])
        else:
            shutil.copy2(os.path.join(ROOT, rel), dest)

    with open(os.path.join(out, "HANDOUT.md"), "w", encoding="utf-8") as f:
        f.write(handout(found, chosen))

    print(f"student copy written to {out} (the assignments are in HANDOUT.md); blanked:")
    for name in chosen:
        print(f"  {name:18s} {where(found, name)}  ({POINTERS[name]})")
    print("students check their work with:")
    for name in chosen:
        print(f"  cd {out} && python -m pytest -m {name}")
    if len(chosen) > 1:
        print(f'  cd {out} && python -m pytest -m "{" or ".join(chosen)}"      # all of them at once')
    return 0


if __name__ == "__main__":
    sys.exit(main())
