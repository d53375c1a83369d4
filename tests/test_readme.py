"""The README's Python example runs as printed, and its commands exist."""

import re

from apc_drake.cli import build_parser
from conftest import ROOT

README = (ROOT / "README.md").read_text()


def test_the_python_example_builds_and_swaps_a_block():
    (code,) = re.findall(r"```python\n(.*?)```", README, flags=re.S)
    scope = {}
    exec(compile(code, "README.md", "exec"), scope)
    # the last diagram built holds the baseline, and both simulated half a second
    assert scope["make_controller"].__name__ == "make_sota_controller"
    assert scope["simulator"].get_context().get_time() == 0.5


def test_every_command_the_readme_names_exists():
    commands = set(re.findall(r"^apc (\w+)", README, flags=re.M))
    commands |= set(re.findall(r"^apc \w+ / apc (\w+)", README, flags=re.M))
    choices = build_parser()._subparsers._group_actions[0].choices
    assert commands and commands <= set(choices), commands - set(choices)


def test_the_readme_is_short_and_links_only_to_files_that_exist():
    assert len(README.splitlines()) <= 200
    for target in re.findall(r"\]\(([^)#]+)\)", README):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), target


def test_ci_runs_the_readmes_commands():
    """.ci/run runs the README's set-up and test commands (with its own venv)."""
    ci = (ROOT / ".ci" / "run").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", README, flags=re.S)
    setup, tests = blocks[0].strip(), blocks[1].strip()
    assert "pip install -e '.[test]'" in setup and "install --quiet -e '.[test]'" in ci
    assert "apc compile diagrams/free_flight_pulse.yaml && " in setup
    assert "apc run diagrams/free_flight_pulse.yaml" in setup
    assert 'apc" compile "$ROOT/diagrams/free_flight_pulse.yaml"' in ci
    assert 'apc" run "$ROOT/diagrams/free_flight_pulse.yaml"' in ci
    assert tests == ".venv/bin/python -m pytest -q -n auto"
    assert '"$VENV/bin/python" -m pytest -q -n auto' in ci
    # the long tests, all of them: the closed-loop ones over the cores, then the serial
    assert '''"$VENV/bin/python" -m pytest -q -m 'slow and not serial' -n auto''' in ci
    assert '''"$VENV/bin/python" -m pytest -q -m 'slow and serial' ''' in ci


def test_the_docs_link_only_to_files_that_exist():
    """Every relative link in docs/ and CHANGELOG.md names a file or folder that exists
    (relative to the page; an anchor after '#' is not checked)."""
    pages = sorted((ROOT / "docs").rglob("*.md")) + [ROOT / "CHANGELOG.md"]
    missing = []
    for page in pages:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if not target.startswith(("http://", "https://", "mailto:")) and \
                    not (page.parent / target).exists():
                missing.append(f"{page.relative_to(ROOT)}: {target}")
    assert not missing, missing
