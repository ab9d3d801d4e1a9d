"""``python -m eval.deploy_bench``'s command line: its help, and bad input refused.

The timings themselves are checked in ``tests/train/test_export.py`` (onnxruntime is
the export extra's).
"""

import pytest

from eval import deploy_bench


def test_help_names_the_arguments(capsys):
    with pytest.raises(SystemExit) as err:
        deploy_bench.main(["--help"])
    assert err.value.code == 0
    out = capsys.readouterr().out
    assert "python -m eval.deploy_bench" in out and "policy" in out and "n_calls" in out


def test_a_missing_policy_is_refused_with_the_file_named(tmp_path, capsys):
    missing = tmp_path / "none.msgpack"
    assert deploy_bench.main([str(missing)]) == 2
    assert str(missing) in capsys.readouterr().err


@pytest.mark.parametrize("n_calls", ["0", "-3"])
def test_fewer_than_one_call_is_refused(n_calls, capsys):
    with pytest.raises(SystemExit) as err:
        deploy_bench.main([str(deploy_bench.DEFAULT_POLICY), n_calls])
    assert err.value.code == 2
    assert "N_CALLS must be >= 1" in capsys.readouterr().err
