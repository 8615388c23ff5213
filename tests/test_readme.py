"""The README's code block runs (README code that is not tested rots)."""

import re


def test_readme_example_runs(repo, one_thread, capsys):
    text = (repo / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README.md has no python code block"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    assert tuple(namespace["command"].linear.shape) == (1, 3, 2)
    assert tuple(namespace["A"].shape) == (1, 6, 64)
    assert namespace["info"].status[0] in ("running", "refining")
    lower, upper = namespace["psm"].lower, namespace["psm"].upper
    q_next = namespace["q_next"]
    assert bool(((q_next >= lower) & (q_next <= upper)).all())
    assert 5.0 < float(namespace["info"].error[0]) < 100.0  # 1-1.5 cm moves, ~0.33 mm/px
    assert "torch.Size([1, 3, 2])" in capsys.readouterr().out
