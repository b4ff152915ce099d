"""Every seed block of the project is named in vlashield.seeds: no two overlap, and no module or
benchmark writes a seed block's first seed of its own."""

import ast
from pathlib import Path

import vlashield
from vlashield.seeds import BLOCKS, SAMPLES, SeedBlock, misplaced_samples, overlapping

ROOT = Path(vlashield.__file__).parent
SOURCES = [*ROOT.rglob("*.py"), *(ROOT.parents[1] / "benchmarks").glob("*.py")]


def test_no_two_blocks_overlap_and_a_planted_overlap_is_found():
    assert overlapping() == []
    planted = BLOCKS | {"planted": SeedBlock("planted", 6_400_000, 10, "inside evaluate", "evaluate")}
    assert overlapping(planted) == [("evaluate", "planted")]
    assert 100_250 in BLOCKS["demos"] and 100_250 not in BLOCKS["check"]


def test_every_sample_lies_inside_a_block_of_its_role_and_a_planted_overlap_is_found():
    assert misplaced_samples() == []
    # a benchmark's fresh block planted over the corruption suite's held-out seeds
    planted = SAMPLES | {"planted": SeedBlock("planted", 6_920_000, 1_000, "a new benchmark", "evaluate")}
    assert misplaced_samples(planted) == ["corruption_suite overlaps planted"]
    tuning = SAMPLES | {"tuning": SeedBlock("tuning", 7_050_000, 1_000, "tuning seeds", "tune")}
    assert misplaced_samples(tuning) == ["tuning lies outside every tune block"]  # in collect_speed
    across = {"across": SeedBlock("across", 6_999_000, 2_000, "past evaluate's end", "evaluate")}
    assert misplaced_samples(across) == ["across lies outside every evaluate block"]


def literal_seeds(path: Path) -> list[str]:
    """``name = <int literal>`` or ``name=<int literal>`` (argparse's ``default=`` beside a ``--...seed``
    flag too) with a seed-like name and a literal of 10,000 or more: a seed block written by hand; and a
    block's first seed plus a literal of 10,000 or more (``EVALUATE.first + 900_000``): a sample of a
    block written as an offset, which :func:`misplaced_samples` cannot check."""
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if (
            isinstance(node, ast.BinOp)
            and isinstance(node.op, ast.Add)
            and isinstance(node.left, ast.Attribute)
            and node.left.attr == "first"
            and isinstance(node.right, ast.Constant)
            and isinstance(node.right.value, int)
            and node.right.value >= 10_000
        ):
            found.append(f"{path.name}:{node.lineno} {ast.unparse(node)}")
        pairs = []
        if isinstance(node, ast.AnnAssign | ast.Assign):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            pairs += [
                (t.id if isinstance(t, ast.Name) else getattr(t, "attr", ""), node.value) for t in targets
            ]
        if isinstance(node, ast.Call):
            flags = [a.value for a in node.args if isinstance(a, ast.Constant) and isinstance(a.value, str)]
            pairs += [(k.arg or "", k.value) for k in node.keywords if "seed" in (k.arg or "")]
            if any("seed" in f for f in flags):
                pairs += [("default", k.value) for k in node.keywords if k.arg == "default"]
        for name, value in pairs:
            if (
                ("seed" in name.lower() or name == "default")
                and isinstance(value, ast.Constant)
                and isinstance(value.value, int)
                and value.value >= 10_000
            ):
                found.append(f"{path.name}:{value.lineno} {name} = {value.value}")
    return found


def test_every_module_takes_its_seeds_from_the_seed_blocks(tmp_path):
    assert [hit for path in SOURCES for hit in literal_seeds(path)] == []
    planted = tmp_path / "planted.py"
    planted.write_text(
        "EVAL_SEED = 6_000_000\nparser.add_argument('--eval-seed', type=int, default=6_400_000)\n"
        "seed = seeds.EVALUATE.first + 900_000\n"
    )
    assert literal_seeds(planted) == [
        "planted.py:1 EVAL_SEED = 6000000",
        "planted.py:2 default = 6400000",
        "planted.py:3 seeds.EVALUATE.first + 900000",
    ]


def test_libero_layouts_split_by_role_and_no_training_or_tuning_seed_reaches_an_evaluation_layout():
    from vlashield.seeds import EVALUATE, TUNE, evaluation_leaks, layout_of, layout_roles

    roles = layout_roles(50)
    assert roles == {"train": range(0, 30), "tune": range(30, 40), "evaluate": range(40, 50)}
    assert evaluation_leaks(50) == [] and evaluation_leaks(10) == []
    assert {layout_of(s, 50) for s in range(EVALUATE.first, EVALUATE.first + 50)} == set(roles["evaluate"])
    assert {layout_of(s, 50) for s in range(TUNE.first, TUNE.first + 50)} == set(roles["tune"])
    assert {layout_of(s, 50) for s in (3, 12_345_678_901)} <= set(roles["train"])  # outside blocks: train
    planted = evaluation_leaks(50, layout=lambda seed, n: seed % n)  # the old rule: seed modulo 50
    assert ("demos", 45) in planted and ("tune", 40) in planted
