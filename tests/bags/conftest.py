import pytest

from bags.convert import convert


@pytest.fixture(scope="session")
def bags_dir(synth_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("bags")
    convert(synth_root, "v1.0-mini", out, workers=1, progress=False)
    return out
