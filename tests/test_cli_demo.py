"""``torchrl-ood demo``'s argument parsing as a new user meets it (issue 18, item 5): help, defaults, choices, and
bad values as argparse errors (exit status 2, one line naming the option) instead of a traceback."""
import pytest

from torchrl_ood.cli import build_parser


@pytest.fixture(scope="module")
def parser():
    return build_parser()


@pytest.mark.parametrize("argv,message", [
    (["--task", "nope"], "argument --task: invalid choice: 'nope'"),
    (["--episodes", "0"], "argument --episodes: must be >= 3, got 0"),
    (["--scenarios", "gravity"], "argument --scenarios: invalid choice: 'gravity'"),
    (["--threads", "0"], "argument --threads: must be >= 1"),
])
def test_bad_values_are_argparse_errors(parser, capsys, argv, message):
    """Mutation caught: removing a ``choices`` / ``_at_least`` (the value reaches ``run_demo`` and fails there)."""
    with pytest.raises(SystemExit) as exit_:
        parser.parse_args(["demo", *argv])
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_scenario_the_task_lacks_is_an_argparse_error(parser, capsys):
    """Mutation caught: dropping the task/scenario check in ``_cli`` (get_scenario raises deep in the run)."""
    args = parser.parse_args(["demo", "--task", "reacher", "--scenarios", "sensor_noise"])
    with pytest.raises(SystemExit) as exit_:
        args.func(args)
    assert exit_.value.code == 2 and "task 'reacher' has no severe scenario sensor_noise" in capsys.readouterr().err


def test_help_shows_every_option_with_its_default_and_plain_text(parser, capsys):
    """Mutation caught: an option without help, or the defaults formatter removed, or reST in the description."""
    with pytest.raises(SystemExit):
        parser.parse_args(["demo", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for option, default in [("--task", "halfcheetah"), ("--scenarios", "['action_offset'"), ("--seed", "0"),
                            ("--threads", "1")]:
        assert option in text and f"(default: {default}" in text.split(option, 2)[-1], option
    assert "dm-reacher" in text.replace("dm- ", "dm-")  # argparse may wrap the task list after a hyphen
    assert "``" not in parser.description


def test_demo_false_alarm_rate_outside_0_1_is_an_argparse_error(capsys):
    """Mutation caught: ``--false-alarm-rate`` parsed as a bare float (a rate of 2 then fails deep in calibration)."""
    import pytest as _pytest

    from torchrl_ood.cli import main as _main

    with _pytest.raises(SystemExit) as exit_info:
        _main(["demo", "--false-alarm-rate", "2"])
    assert exit_info.value.code == 2 and "between 0 and 1" in capsys.readouterr().err
