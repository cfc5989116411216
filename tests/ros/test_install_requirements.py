"""The set-up step's installer: uv is told what pip is configured with, and pip does the
work where uv cannot be told (`make venv` runs the whole step; CI's clean clone runs it)."""

from oebevseg_ros.install_requirements import main, pip_settings, uv_arguments

LISTING = """\
:env:.cert='/etc/ssl/certs/ca-certificates.crt'
:env:.default-timeout='180'
:env:.find-links='/opt/wheels'
global.cert='/somewhere/else.crt'
global.constraint='/etc/xdg/pip/constraints.txt'
global.extra-index-url='file:///opt/pypi/simple\\nfile:///opt/pypi-more/simple'
global.find-links='/old/wheels'
install.index-url='https://mirror.example/simple'
download.index-url='https://not-for-install.example/simple'
"""


def test_pip_settings_take_the_most_specific_source():
    s = pip_settings(LISTING)
    assert s["find-links"] == "/opt/wheels"  # the variable over the config file
    assert s["cert"] == "/etc/ssl/certs/ca-certificates.crt"
    assert s["index-url"] == "https://mirror.example/simple"  # install's, not download's
    assert s["constraint"] == "/etc/xdg/pip/constraints.txt"


def test_uv_is_told_every_index_find_links_and_constraint():
    flags, env = uv_arguments(pip_settings(LISTING))
    pairs = list(zip(flags[::2], flags[1::2]))
    assert ("--index-strategy", "unsafe-best-match") in pairs  # pip's choice across indexes
    assert ("--find-links", "/opt/wheels") in pairs
    assert ("--extra-index-url", "file:///opt/pypi/simple") in pairs
    assert ("--extra-index-url", "file:///opt/pypi-more/simple") in pairs
    assert ("--index-url", "https://mirror.example/simple") in pairs
    assert ("--constraint", "/etc/xdg/pip/constraints.txt") in pairs
    assert env["UV_HTTP_TIMEOUT"] == "180"


def test_a_setting_uv_is_not_told_leaves_the_work_to_pip():
    said = uv_arguments(pip_settings("global.only-binary=':all:'\nglobal.pre='true'\n"))
    assert said == "pip is configured with only-binary=':all:', which uv is not told"


def test_bad_arguments_are_one_line(tmp_path, capsys):
    assert main([]) == 2 and "usage:" in capsys.readouterr().err
    assert main([str(tmp_path / "none.txt"), str(tmp_path)]) == 2
    assert f"{tmp_path / 'none.txt'} is not a file" in capsys.readouterr().err
    assert main(["", ""]) == 2 and "an empty path is not a file" in capsys.readouterr().err
