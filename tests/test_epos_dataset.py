"""Reading I-EPOS dataset folders, and refusing bad ones with the file and line."""

from pathlib import Path

import numpy as np
import pytest

from dorl_runtime.epos.dataset import DatasetError, agent_ids, plans_path, read_dataset, write_dataset

TINY = Path(__file__).resolve().parents[1] / "examples" / "epos-tiny"


def _write(folder: Path, plans: dict[int, str], target: str | None = "1,2,3") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for aid, text in plans.items():
        (folder / f"agent_{aid}.plans").write_text(text)
    if target is not None:
        (folder / "goal.target").write_text(target + "\n")
    return folder


def test_reads_the_example_dataset():
    data = read_dataset(TINY)
    assert data.ids == tuple(range(12))
    assert data.dim == 24 and data.target.shape == (24,)
    assert all(v.shape == (8, 24) for v in data.values)
    assert data.costs[0][0] == 0.875
    problem = data.problem()
    assert problem.agents == 12 and not problem.plans[0].sparse


def test_ids_come_from_file_names_and_plans_can_be_limited(tmp_path):
    folder = _write(tmp_path / "d", {0: "0.5:1,0,0\n1:0,1,0\n\n", 10: "0:0,0,1\n", 2: "2:1,1,1\n0:0,0,0\n"})
    data = read_dataset(folder, max_plans=1)
    assert data.ids == (0, 2, 10)
    assert [v.shape[0] for v in data.values] == [1, 1, 1]
    np.testing.assert_array_equal(data.values[2], [[0, 0, 1]])
    full = read_dataset(folder)
    assert [c.tolist() for c in full.costs] == [[0.5, 1.0], [2.0, 0.0], [0.0]]


def test_sparse_problem_for_integer_plans(tmp_path):
    folder = _write(tmp_path / "d", {0: "0:1,0,0,0,0,0,0,0\n", 1: "0:0,0,0,0,0,0,0,1\n"}, target="0,1,0,0,0,0,0,1")
    problem = read_dataset(folder).problem(sparse=True)
    assert problem.plans[0].sparse and problem.integral


@pytest.mark.parametrize(
    "text, match",
    [
        ("0.5:1,2,3\n1.0 1,2,3\n", r"agent_0\.plans:2: expected 'cost:v0,v1,...'"),
        ("0.5:1,2,3\nabc:1,2,3\n", r"agent_0\.plans:2: plan cost 'abc' is not a number"),
        ("0.5:1,2,x\n", r"agent_0\.plans:1: 'x' in the plan is not a number"),
        ("0.5:1,,3\n", r"agent_0\.plans:1: empty value"),
        ("0.5:1,2,3\n0.1:1,2\n", r"agent_0\.plans:2: plan has 2 values, the first plan of this file has 3"),
        ("0.5:1,2,inf\n", r"agent_0\.plans:1: the plan has a non-finite value"),
        ("\n\n", r"agent_0\.plans: no plans"),
    ],
)
def test_malformed_plans_name_file_and_line(tmp_path, text, match):
    folder = _write(tmp_path / "d", {0: text})
    with pytest.raises(DatasetError, match=match):
        read_dataset(folder)


def test_plans_of_unequal_length_across_agents(tmp_path):
    folder = _write(tmp_path / "d", {0: "0:1,2,3\n", 1: "0:1,2\n"})
    with pytest.raises(DatasetError, match=r"agent_1\.plans: plans have 2 values, agent_0\.plans has 3"):
        read_dataset(folder)


def test_empty_folder_and_missing_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no agent_<i>.plans files"):
        read_dataset(tmp_path / "empty")
    with pytest.raises(DatasetError, match="not a folder"):
        read_dataset(tmp_path / "nope")


def test_target_problems(tmp_path):
    with pytest.raises(DatasetError, match="the target has 2 values, plans have 3"):
        read_dataset(_write(tmp_path / "a", {0: "0:1,2,3\n"}, target="1,2"))
    with pytest.raises(DatasetError, match="no \\*.target file"):
        read_dataset(_write(tmp_path / "b", {0: "0:1,2,3\n"}, target=None))
    assert read_dataset(tmp_path / "b", need_target=False).target is None  # var needs no goal
    folder = _write(tmp_path / "c", {0: "0:1,2,3\n"})
    (folder / "other.target").write_text("3,2,1\n")
    with pytest.raises(DatasetError, match="several target files .*choose one with --target"):
        read_dataset(folder)
    assert read_dataset(folder, target=folder / "other.target").target.tolist() == [3, 2, 1]
    (folder / "other.target").write_text("3,2,1\n4,5,6\n")
    with pytest.raises(DatasetError, match=r"other\.target:2: the target must be one comma-separated line"):
        read_dataset(folder, target=folder / "other.target")
    (folder / "other.target").write_text("3,2,b\n")
    with pytest.raises(DatasetError, match=r"other\.target:1: 'b' in the target is not a number"):
        read_dataset(folder, target=folder / "other.target")


def test_written_dataset_reads_back(tmp_path):
    # GIVEN plans of three agents (integer counts and fractional values) and a goal
    plans = {
        0: (np.array([[1, 0, 2], [0, 0, 1]]), np.array([0.5, 0.125])),
        7: (np.array([[0.25, 1.5, 0.0]]), np.array([1.0])),
        12: (np.array([[3, 3, 3], [0, 1, 0]]), np.array([0.0, 0.75])),
    }
    # WHEN they are written and read back
    folder = write_dataset(tmp_path / "d", plans, goal=np.array([1, 2, 3]))
    data = read_dataset(folder)
    # THEN ids, values, costs and the goal are the ones written
    assert agent_ids(folder) == data.ids == (0, 7, 12)
    for i, aid in enumerate(data.ids):
        np.testing.assert_array_equal(data.values[i], plans[aid][0])
        np.testing.assert_array_equal(data.costs[i], plans[aid][1])
        assert plans_path(folder, aid).is_file()
    assert data.target.tolist() == [1, 2, 3]
    assert plans_path(folder, 0).read_text() == "0.5:1,0,2\n0.125:0,0,1\n"


def test_files_that_are_not_agents_are_ignored(tmp_path):
    folder = _write(tmp_path / "d", {3: "0:1,2,3\n", 1: "0:3,2,1\n"})
    for name in ("agent_x.plans", "agent_.plans", "agent_2.plans.bak", "agent_-4.plans", "notes.txt"):
        (folder / name).write_text("0:9,9,9\n")
    assert agent_ids(folder) == (1, 3)
    assert read_dataset(folder).ids == (1, 3)
    assert plans_path(folder, 3).name == "agent_3.plans"


def test_files_that_are_not_text_name_file_and_line(tmp_path):
    folder = _write(tmp_path / "d", {0: "0:1,0\n", 1: "0:1,0\n1:0,1\n"}, target="1,1")
    (folder / "agent_1.plans").write_bytes(b"0:1,0\n1:0,\xff1\n")
    with pytest.raises(DatasetError, match=r"agent_1\.plans:2: not UTF-8 text \(byte 0xff\)"):
        read_dataset(folder)
    (folder / "agent_1.plans").write_text("0:1,0\n")
    (folder / "goal.target").write_bytes(b"\x00\x00\xfe\xff")
    with pytest.raises(DatasetError, match=r"goal\.target:1: not UTF-8 text"):
        read_dataset(folder)
