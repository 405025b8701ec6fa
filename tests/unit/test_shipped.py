"""The shipped simulator configurations and missions, found by name in a checkout and in an
installed package's data folders (:mod:`qball_common.shipped`)."""
from __future__ import annotations

from pathlib import Path

import pytest

from qball_common import shipped

REPO = Path(__file__).resolve().parents[2]


def test_every_file_of_the_checkout_is_found_by_name():
    for kind, suffixes in shipped.KINDS.items():
        files = sorted(p for p in (REPO / kind).iterdir() if p.suffix in suffixes)
        assert files, kind
        assert shipped.names(kind) == [p.name for p in files]
        for p in files:
            assert shipped.find(kind, p.name) == p
    # without a suffix: the first of the kind's (the .plan of a mission)
    assert shipped.find("configs", "paper_weak") == REPO / "configs" / "paper_weak.toml"
    assert shipped.find("missions", "square") == REPO / "missions" / "square.plan"


def test_an_installed_package_finds_its_files_under_share(tmp_path, monkeypatch):
    # a package installed with pip install --user: no checkout beside the packages, the
    # files under the user's base (before, only the environment's prefix was searched)
    base = tmp_path / "userbase"
    where = base / "share" / shipped.PROJECT_DATA / "configs"
    where.mkdir(parents=True)
    (where / "paper_strong.toml").write_text("# shipped\n")
    monkeypatch.setattr(shipped, "_CHECKOUT", tmp_path / "no-checkout")
    monkeypatch.setattr(shipped.site, "getuserbase", lambda: str(base))
    monkeypatch.setattr(shipped.sysconfig, "get_path",
                        lambda name, scheme=None: str(tmp_path / "prefix" / name))
    monkeypatch.setattr(shipped.sys, "prefix", str(tmp_path / "prefix"))
    assert shipped.find("configs", "paper_strong") == where / "paper_strong.toml"
    with pytest.raises(FileNotFoundError) as err:
        shipped.find("configs", "paper_weak")
    text = str(err.value)
    assert "no shipped simulator configuration 'paper_weak' (shipped: paper_strong.toml)" in text
    assert str(where) in text and str(tmp_path / "no-checkout" / "configs") in text


def test_a_file_wins_over_a_shipped_name_and_a_path_is_never_looked_up(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert shipped.resolve("square", "missions") == REPO / "missions" / "square.plan"
    (tmp_path / "paper_spiral").mkdir()  # a folder of that name hides nothing (the main
    # job's --out paper_weak, run twice)
    assert shipped.resolve("paper_spiral", "missions") == REPO / "missions" / "paper_spiral.plan"
    (tmp_path / "square").write_text("mine")  # a file of that name in the working directory
    assert shipped.resolve("square", "missions") == Path("square")
    # a path (with a folder) is the user's, even when it does not exist
    assert shipped.resolve("sub/paper_weak.toml", "configs") == Path("sub/paper_weak.toml")
    with pytest.raises(FileNotFoundError) as err:
        shipped.resolve("paper_calm", "configs")
    assert str(err.value) == ("paper_calm: no such file (nor a shipped simulator configuration: "
                              "paper_strong.toml, paper_weak.toml)")
    with pytest.raises(ValueError, match="unknown kind"):
        shipped.data_dirs("plots")


def test_the_programs_take_a_shipped_name(tmp_path, monkeypatch):
    from gcs_tools.cli import main as gcs_main
    from sitl.params import ConfigError, load_config

    monkeypatch.chdir(tmp_path)  # no configs/ or missions/ here
    assert load_config("paper_weak") == load_config(REPO / "configs" / "paper_weak.toml")
    with pytest.raises(ConfigError, match="cannot read paper_calm: no such file"):
        load_config("paper_calm")
    assert gcs_main(["mission", "validate", "square"]) == 0
    assert gcs_main(["mission", "validate", "paper_spiral.waypoints"]) == 0
    assert gcs_main(["mission", "validate", "triangle"]) == 2
    assert gcs_main(["mission", "validate", "./square"]) == 2  # a path: the user's (missing)


def test_the_main_job_names_the_wind_of_its_configuration(tmp_path, monkeypatch):
    # the wind level of the report (its paper row, its description) is the configuration's:
    # before, --sim-config paper_weak was reported as the default --wind strong
    from qball_flights import paper_flight as pf

    monkeypatch.chdir(tmp_path)
    def level(**kw):
        opts = pf.PaperFlightOptions(out_dir=tmp_path, **kw)
        return pf._wind_level(opts, pf._sim_config(opts))

    assert level() == "strong" and level(wind="weak") == "weak"
    assert level(wind="none", sim_config=Path("paper_strong")) == "none"  # flown calm
    assert level(sim_config=Path("paper_weak")) == "weak"
    assert level(sim_config=REPO / "configs" / "paper_strong.toml", wind="weak") == "strong"
    mine = tmp_path / "mine.toml"
    mine.write_text((REPO / "configs" / "paper_weak.toml").read_text())
    assert level(sim_config=mine) is None  # its wind is its own: no paper row to compare
    with pytest.raises(pf.InputError, match="--sim-config paper_calm: no such file"):
        pf._sim_config(pf.PaperFlightOptions(out_dir=tmp_path, sim_config=Path("paper_calm")))
