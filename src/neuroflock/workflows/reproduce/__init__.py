"""``neuroflock reproduce``: the paper's whole chain in one command, stage by stage.

Stages (each in its own folder under REPORT, each skipped on a rerun when its
config hash matches a finished stage; generation and training also resume inside a
stage after a kill):

1. ``data/SCENARIO``: CMPC training data (seed 1; evaluation uses seed 0, so no
   evaluation state was seen in training);
2. ``models/SCENARIO-ARCH[-sSEED]``: DNN and LSTM DNCs;
3. ``eval/KEY``: every controller (CMPC, DMPC, Reynolds, the DNCs) from the same
   initial states: Tables I-III, Fig. 3, generalisation to 35 agents and to 10
   obstacles, with step times;
4. ``index.html``: the self-contained report with the paper's numbers beside ours and
   a PASS/FAIL line per claim.

The evaluation configs are package data, ``neuroflock/configs/paper/*.toml`` (one per
table/figure); a profile, ``neuroflock/configs/profiles/NAME.toml``, chooses the
evaluations and scales them: ``quick`` (the shipped models on fewer evaluation runs,
and a chain check trained at small budgets) or ``paper`` (the paper's sizes, every
model trained); each file states its numbers, and the report's header repeats them
from the loaded profile (:func:`profile_summary`). Both are read through
:mod:`importlib.resources`, so they work from an installed wheel.

Modules: :mod:`.profiles` (the profiles and the paper configs they scale),
:mod:`.stages` (stage records, markers and the runner), :mod:`.work` (what each stage
does) and :mod:`.orchestrate` (:func:`~.orchestrate.reproduce`).
"""
