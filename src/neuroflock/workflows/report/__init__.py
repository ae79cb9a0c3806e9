"""A self-contained HTML report: our numbers beside the paper's, PASS/FAIL per claim.

The report is built only from files on disk (each evaluation folder's
``evaluation.json`` and ``config.toml`` files, each model's ``model.json``, figures
and animations), so it can be rebuilt at any time (``neuroflock reproduce`` does it
as its last stage). Images and animations are embedded as base64 data URIs, and a
trajectory player (:mod:`neuroflock.workflows.player`) carries a few runs of every
controller in the page: ``index.html`` is one file that opens anywhere.

What makes it a page a reader can check:

- a header says which profile ran, which learned models were evaluated (shipped with
  the package or trained in this run, with their provenance), how many runs each
  evaluation flew from which seed, and what PASS and FAIL mean;
- every claim line gives its sample size and a 95% interval of the quantity it tests,
  and every number it cites also appears in a table on the page;
- a fragmented flock (more than one connected group at the end of some run) is
  flagged in its table row;
- no section or heading is left without content, and no heading repeats.

Intervals are computed from what the evaluation folders store: Student t intervals
from the per-run mean, SD and number of runs (paired over runs where the
evaluation stored the paired differences), Wilson intervals for collision rates over
states, and the bias-corrected bootstrap intervals ``compare_plants`` stores for Fig. 5.

Modules: :mod:`.intervals` (the statistics), :mod:`.claims` (PASS/FAIL per claim),
:mod:`.provenance` (which models, from where), :mod:`.cells` (the HTML building
blocks), :mod:`.header`, :mod:`.tables` and :mod:`.sections` (the page's parts) and
:mod:`.page` (:func:`~.page.write_report`).
"""
