"""What the notebook tests share: the stored-without-outputs check and a run that reads variables back out."""

import json

import pytest

#: the line prefix of the cell appended to a notebook to print its variables as JSON
MARK = "NOTEBOOK_RESULTS_JSON="


def _nbformat():
    return pytest.importorskip("nbformat", reason="nbformat not installed (pip install '.[test]')")


def assert_stored_without_outputs(path):
    """The notebook at ``path`` is valid and every code cell is stored without outputs."""
    nbformat = _nbformat()
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "the notebook has no code cells"
    for c in code:
        assert c.outputs == [] and c.execution_count is None, "clear the outputs before committing"


def run_and_read(path, expression, *, timeout):
    """Execute the notebook at ``path`` (in its folder) and return ``expression`` evaluated in its namespace.

    ``expression`` is Python source of a JSON-serialisable value built from the notebook's variables;
    a cell appended at the end prints it after :data:`MARK`. The test fails on any error output.
    """
    nbformat = _nbformat()
    nbclient = pytest.importorskip("nbclient", reason="nbclient not installed (pip install '.[test]')")
    pytest.importorskip("ipykernel", reason="ipykernel not installed (pip install '.[test]')")
    nb = nbformat.read(path, as_version=4)
    nb.cells.append(nbformat.v4.new_code_cell(f"import json as _json\nprint({MARK!r} + _json.dumps({expression}))"))
    client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=timeout,
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    text = "".join(o.get("text", "") for o in nb.cells[-1].outputs if o.output_type == "stream")
    return json.loads(next(ln for ln in text.splitlines() if ln.startswith(MARK))[len(MARK):])
