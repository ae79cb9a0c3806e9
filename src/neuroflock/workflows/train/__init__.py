"""Supervised training of a DNC from CMPC trajectories (paper Sec. III-C, IV).

Modules: :mod:`.config` (:class:`~.config.TrainConfig` and its checks), :mod:`.epoch`
(the jitted epoch and validation), :mod:`.checkpoint` (resumable checkpoints) and
:mod:`.fit` (:func:`~.fit.fit`, whose docstring describes the procedure).
"""
