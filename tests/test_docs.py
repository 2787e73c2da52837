"""The documents say what the code does."""

from pathlib import Path

from atari_dqn.config import FIELDS
from atari_dqn.settings import settings_table

ROOT = Path(__file__).resolve().parents[1]


def test_settings_page_is_the_code_s_own_table():
    text = (ROOT / "docs" / "settings.md").read_text()
    assert text[text.index("| setting |"):] == settings_table(), "regenerate docs/settings.md from settings_table()"


def test_every_setting_the_docs_tell_users_to_set_exists():
    import re

    for page in ("README.md", "docs/deviations.md", "docs/checkpoints.md"):
        named = set(re.findall(r"--set ([a-z_]+)=", (ROOT / page).read_text()))
        assert named <= set(FIELDS), (page, named - set(FIELDS))


def test_readme_opens_with_the_two_commands_and_ci_runs_the_test_one():
    readme = (ROOT / "README.md").read_text()
    assert "make train" in readme and "make test" in readme
    assert "make test" in (ROOT / ".ci" / "run").read_text()


def test_the_docs_compare_with_the_paper_s_200m_frames():
    """The paper's "50 million frames" are agent steps: no page calls the paper's length 50M frames."""
    for page in ("README.md", "docs/deviations.md", "docs/settings.md"):
        text = (ROOT / page).read_text()
        assert "50M frames" not in text and "50M emulator frames" not in text, page
    assert "200M frames" in (ROOT / "README.md").read_text()
    assert "200M frames" in (ROOT / "docs" / "settings.md").read_text()


def _make_train_command(*variables: str) -> str:
    import subprocess

    out = subprocess.run(["make", "-n", "-C", str(ROOT), "train", *variables], capture_output=True, text=True,
                         check=True).stdout
    (line,) = [line for line in out.splitlines() if "atari-dqn train" in line]
    return line


def test_make_train_resume_runs_as_the_readme_shows():
    """`make train ARGS="--resume runs/..."` must not add --game, which --resume refuses."""
    line = _make_train_command("ARGS=--resume runs/DemonAttack-nature-seed0")
    assert line.endswith("atari-dqn train  --resume runs/DemonAttack-nature-seed0") and "--game" not in line
    assert "--game Pong --frames 10M" in _make_train_command("GAME=Pong", "ARGS=--frames 10M")


def test_license_and_citation_agree_with_the_package():
    import re

    import atari_dqn

    pyproject = (ROOT / "pyproject.toml").read_text()
    version = re.search(r'^version = "([^"]+)"', pyproject, flags=re.M).group(1)
    assert 'license = { text = "MIT" }' in pyproject and (ROOT / "LICENSE").read_text().startswith("MIT License")
    citation = (ROOT / "CITATION.cff").read_text()
    assert f"\nversion: {version}\n" in citation and version == atari_dqn.__version__
    assert "license: MIT" in citation and "doi: 10.1038/nature14236" in citation


def test_the_report_preset_cites_the_student_report_by_its_title():
    from atari_dqn.cli import build_parser
    from atari_dqn.config import REPORT_TITLE

    assert f'title: "{REPORT_TITLE}"' in (ROOT / "CITATION.cff").read_text()
    deviations = " ".join((ROOT / "docs" / "deviations.md").read_text().split())
    assert REPORT_TITLE in deviations and "student report" in deviations
    train = next(a for a in build_parser()._actions if a.dest == "command").choices["train"]
    (preset,) = [a for a in train._actions if a.dest == "preset"]
    assert "student report" in preset.help and REPORT_TITLE.split(":")[0] in preset.help


def _result_rows() -> list[dict[str, str]]:
    """The rows of the README's tables of runs (under "Results against the papers", with a logs column)
    as {header: cell}."""
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("### Results against the papers"):readme.index("\n## ", readme.index(
        "### Results against the papers"))]
    rows, header = [], None
    for line in section.splitlines():
        if not line.startswith("|"):
            header = None
            continue
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if header is None:
            header = [cell.split(" (")[0] for cell in cells]
        elif "logs" in header and not set(cells[0]) <= set("-: "):
            rows.append(dict(zip(header, cells, strict=True)))
    return rows


def test_every_result_the_readme_shows_is_what_its_logs_in_results_give():
    """A number in the results tables is read off the run's own logs, kept under results/ (the run's
    config.json and CSV files), with the reading `report` uses: the training return at the paper's
    frame count (or where the run stands), and the frames trained. Every kept run has its row."""
    from atari_dqn.envs.games import display_name
    from atari_dqn.runs.rundata import load_run
    from atari_dqn.views.report import published_frames, trained_frames
    from atari_dqn.views.statistics import training_return

    rows = _result_rows()
    assert rows and all({"game", "agent", "training return", "at frames", "logs"} <= row.keys() for row in rows)
    kept = {row["logs"].strip("`"): row for row in rows if row["logs"].startswith("`results/")}
    assert sorted(kept) == sorted(str(p.relative_to(ROOT)) for p in (ROOT / "results").glob("*/*") if p.is_dir())
    for path, row in kept.items():
        run = load_run(ROOT / path)
        assert run.skipped_rows == 0, path
        assert row["game"] == display_name(run.config.game) and row["agent"] == f"`{run.config.preset}`", path
        assert path.endswith(f"-seed{run.config.seed}")
        assert row.get("seed", "0") == str(run.config.seed), (path, row.get("seed"))
        frames = min(trained_frames(run), published_frames(run))
        value, _ = training_return(run.episodes["frames"], run.episodes["score"], published_frames(run))
        assert row["training return"].strip("*") == f"{value:.2f}", (path, row["training return"], value)
        assert row["at frames"].split(" ")[0] == f"{frames:,}", (path, row["at frames"], frames)
        assert ("(done)" in row["at frames"]) == (trained_frames(run) >= run.config.total_frames), path


def test_the_readme_s_table_over_seeds_is_the_finished_kept_runs_mean_and_standard_error():
    """The table over seeds is `report`'s MinAtar table of every finished `minatar-dqn` run kept in
    results/minatar: each game's seeds, mean ± standard error, at 5M frames."""
    from atari_dqn.envs.scores import minatar_table
    from atari_dqn.runs.rundata import load_run
    from atari_dqn.views.report import minatar_results, trained_frames

    runs = [load_run(p) for p in sorted((ROOT / "results" / "minatar").glob("*-minatar-dqn-seed*"))]
    finished = [run for run in runs if trained_frames(run) >= run.config.total_frames]
    assert len({run.config.game for run in finished}) == 5  # every game has a finished seed
    readme = (ROOT / "README.md").read_text()
    start = readme.index("| game | random | Young & Tian 2019 DQN")
    table = readme[start:readme.index("\n\n", start) + 1]
    assert table == minatar_table(*minatar_results(finished))
