"""The command line's own behaviour: version, help, one-line errors, negative values."""

import sys

import pytest

from needlenav.cli import _join_negative_values, main


def test_version_prints_and_exits_zero(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert "needlenav" in capsys.readouterr().out


def test_unknown_subcommand_is_one_line_exit_2(capsys):
    assert main(["no-such-command"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "error" in err


def test_negative_coordinate_after_option_is_a_value():
    argv = ["plan", "--entry", "-38.5,21,57", "--target=-1,2,3", "--seed", "-1"]
    assert _join_negative_values(argv) == ["plan", "--entry=-38.5,21,57", "--target=-1,2,3", "--seed=-1"]


@pytest.mark.parametrize("argv", [
    ["estimate", "--params", "p.toml", "--log", "l.csv", "--seed", "-1", "--out", "e.csv"],
    ["simulate", "--model", "spbn", "--seed", "-1", "--out", "sim"],
    ["plan", "--scene", "mni", "--entry", "0,0,60", "--target", "0,0,0", "--seed", "-1", "--out", "p"],
])
def test_a_negative_seed_is_bad_input_for_every_command(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert "--seed must be >= 0, got -1" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_dask_backend_without_dask_says_what_to_install_and_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "dask", None)  # import dask -> ImportError, as without the extra
    monkeypatch.setitem(sys.modules, "dask.distributed", None)
    out = tmp_path / "bench"
    code = main(["bench", "planning", "--out", str(out), "--quick", "--backend", "dask"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert 'pip install "needlenav[dask]"' in err
    assert not out.exists()
