"""The README tells the truth: its Python example runs, its commands are the ones CI and the
package know, and nothing in the repository points outside it."""

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_the_python_example_runs(capsys):
    block = re.search(r"```python\n(.*?)```", README, re.S).group(1)
    exec(compile(block, "README.md", "exec"), {})
    collided, distance = capsys.readouterr().out.split()
    assert collided in ("True", "False") and float(distance) >= 0.0


def test_the_first_lines_are_the_install_and_run_and_the_test_commands():
    commands = re.search(r"```bash\n(.*?)```", README, re.S).group(1).strip().splitlines()
    assert commands == ["pip install -e . && python -m scbf_mujoco.run tracking --render",
                        "pip install -e '.[test]' && pytest"]


def test_nothing_in_the_repository_points_outside_it():
    outside = "/".join(("..", "shared"))          # spelled so that this file does not match itself
    found = subprocess.run(["git", "grep", "-l", "-e", outside, "--", ".", ":!.ci"], cwd=ROOT,
                           capture_output=True, text=True)
    if found.returncode == 128:          # not a git checkout (an unpacked sdist): nothing to check against
        return
    assert found.stdout.strip() == "", found.stdout


def test_the_readme_has_the_block_the_benchmark_generates():
    """`benchmark --preset full --readme README.md` replaces exactly one block."""
    from scbf_mujoco.reporting.leaderboard import replace_block

    replaced = replace_block(README, "headline", "| table |\n")
    assert "| table |\n<!-- end generated: headline -->" in replaced
    assert replaced.replace("| table |\n", "") != README          # the old content was taken out
