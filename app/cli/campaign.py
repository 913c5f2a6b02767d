"""`preflab campaign ...`: labeling campaigns, runs that people label from a pairs file with no learner."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from app.cli.data import DB_HELP, open_db
from app.store.campaign_import import import_campaign
from app.store.campaigns import MAX_K, CampaignConfig, CampaignError, check_file
from app.store.runs import GOLD_SETTINGS
from learner.envs import ENV_NAMES


def _fail(message: str) -> None:
    click.echo(f"error: {message}", err=True)
    sys.exit(1)


def _range(key: str) -> click.ParamType:
    kind, low, high = GOLD_SETTINGS[key]
    return click.IntRange(low, high) if kind is int else click.FloatRange(low, high)


@click.group("campaign")
def campaign_group() -> None:
    """Labeling campaigns: people label a file of pairs (docs/pair-files.md); no learner runs."""


@campaign_group.command("new")
@click.option("--env", "env", type=click.Choice(ENV_NAMES), required=True, help="The env of every pair.")
@click.option(
    "--pairs",
    "pairs_file",
    type=click.Path(exists=True, dir_okay=False, path_type=Path),
    required=True,
    help="Pairs file (.jsonl or .jsonl.gz) with each side's physics states; labels, if any, go into meta.",
)
@click.option(
    "--k",
    type=click.IntRange(1, MAX_K),
    default=CampaignConfig.k,
    show_default=True,
    help="Labels wanted per pair, from different annotators.",
)
@click.option(
    "--gold",
    "gold_first",
    type=_range("gold_first"),
    help="Qualify annotators on their first N pairs, gold pairs chosen from the true rewards "
    "(0: no qualification). Default: a run's (5).",
)
@click.option("--gold-pass", type=_range("gold_pass"), help="Right gold answers needed among those.")
@click.option("--gold-rate", type=_range("gold_rate"), help="Share of gold pairs after qualifying.")
@click.option("--gold-margin", type=_range("gold_margin"), help="Relative return gap a gold pair needs.")
@click.option("--instruction", help='What "better" means, shown to annotators (default: the env\'s).')
@click.option("--run", "run_id", help="Run id to use; an existing campaign of ENV gets the file's new pairs.")
@click.option(
    "--start/--no-start",
    default=True,
    show_default=True,
    help="Open it to annotators now (else start it from the dashboard).",
)
@click.option("--db", "db_url", help=DB_HELP)
@click.option("--progress/--no-progress", default=True, help="Show progress bars on stderr.")
def new_command(env: str, pairs_file: Path, k: int, gold_first: int | None, gold_pass: int | None,
                gold_rate: float | None, gold_margin: float | None, instruction: str | None, run_id: str | None,
                start: bool, db_url: str | None, progress: bool) -> None:  # fmt: skip
    """Make a campaign of PAIRS: check every line (nothing is written if one is bad), then add the run and
    its pairs; `preflab serve`'s render workers render them and annotators label them. The run id is
    printed alone on the last line."""
    from tqdm import tqdm

    from app.config import utcnow

    t0 = time.perf_counter()
    try:
        cfg = CampaignConfig(env=env, k=k, run_id=run_id, gold_first=gold_first, gold_pass=gold_pass,
                             gold_rate=gold_rate, gold_margin=gold_margin, instruction=instruction,
                             start=start)  # fmt: skip
        with tqdm(desc="check", unit="line", disable=not progress, mininterval=1.0, file=sys.stderr) as bar:
            checked = check_file(pairs_file, env, tick=lambda: bar.update(1))
        engine = open_db(db_url)  # after the check: a bad file leaves even a new database untouched
        with tqdm(desc="import", total=checked.lines, unit="line", disable=not progress, mininterval=1.0,
                  file=sys.stderr) as bar:  # fmt: skip
            result = import_campaign(engine, checked, cfg, utcnow(), tick=lambda: bar.update(1))
    except CampaignError as exc:
        _fail(str(exc))
    old = sum(len(v) for v in checked.old_labels.values())
    click.echo(f"campaign {result.run_id} ({env}, k={k}, {'new' if result.created else 'existing'}): added "
               f"{result.pairs_added} pairs, {result.pairs_present} there already, {old} old labels kept in meta, "
               f"from {result.lines} lines in {time.perf_counter() - t0:.1f} s")  # fmt: skip
    click.echo(result.run_id)
