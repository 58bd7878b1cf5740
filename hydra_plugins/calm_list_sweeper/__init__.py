"""Hydra sweeper ``hydra/sweeper=calm``: the basic sweeper plus one-at-a-time designs
(``hydra.sweeper.one_at_a_time``); see :mod:`.calm_sweeper`."""
