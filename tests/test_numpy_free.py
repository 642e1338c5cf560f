"""The project never imports NumPy: dm_control's arrays become tensors in envs.py.

The check parses every project .py file with `ast` (so comments and strings that merely mention
numpy do not count) and reports each offending import as file:line.
"""

import ast
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SKIP_DIRS = {"venv", ".venv", "runs", "__pycache__"}  # plus every hidden directory (.git, .ci, ...)


def project_files(root=ROOT):
    """Every .py file of the project: the repository root and its sub-folders such as tests/."""
    files = []
    for folder, dirs, names in os.walk(root):
        dirs[:] = sorted(d for d in dirs if d not in SKIP_DIRS and not d.startswith("."))
        files += [os.path.join(folder, n) for n in sorted(names) if n.endswith(".py")]
    return files


def _is_numpy(module):
    return module is not None and (module == "numpy" or module.startswith("numpy."))


def numpy_imports(source, filename="<string>"):
    """List 'file:line: statement' for each import of numpy (or numpy.*) in `source`."""
    found = []
    for node in ast.walk(ast.parse(source, filename=filename)):
        if isinstance(node, ast.Import):
            hit = any(_is_numpy(alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            hit = node.level == 0 and _is_numpy(node.module)
        elif isinstance(node, ast.Call):
            # __import__("numpy") / importlib.import_module("numpy")
            name = getattr(node.func, "id", None) or getattr(node.func, "attr", None)
            hit = (name in ("__import__", "import_module") and node.args
                   and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)
                   and _is_numpy(node.args[0].value))
        else:
            continue
        if hit:
            found.append(f"{filename}:{node.lineno}: {ast.get_source_segment(source, node)}")
    return found


def test_no_project_file_imports_numpy():
    files = project_files()
    names = {os.path.relpath(f, ROOT) for f in files}
    assert "envs.py" in names and os.path.join("tests", "test_numpy_free.py") in names, names
    found = []
    for path in files:
        with open(path, encoding="utf-8") as f:
            found += numpy_imports(f.read(), os.path.relpath(path, ROOT))
    assert not found, "project files must not import NumPy:\n" + "\n".join(found)


def test_the_check_catches_numpy_imports():
    source = (
        "import os\n"
        "import numpy as np\n"
        "from numpy.random import default_rng\n"
        "def f():\n"
        "    import numpy.linalg\n"
        "    return __import__('numpy')\n"
    )
    found = numpy_imports(source, "bad.py")
    assert [line.split(":")[1] for line in found] == ["2", "3", "5", "6"], found
    assert found[0] == "bad.py:2: import numpy as np"


def test_the_check_ignores_lookalikes():
    source = (
        "import numpyro\n"  # a different package whose name starts with numpy
        "from . import numpy\n"  # a relative import of a local module
        "x = 'import numpy'  # numpy in a string or comment\n"
        "y = torch.zeros(3).numpy()\n"  # a tensor method, no import
    )
    assert numpy_imports(source) == []
