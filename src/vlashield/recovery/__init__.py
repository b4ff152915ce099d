"""Corrections learned from recoveries, the generation after Phase 2: what the scripted expert does from
the states the frozen policy fails from (``data``), corrections trained to do the same through the frozen
policy (``corrections``: the behaviour-grounded residual, its action-head and random controls), DAgger
rounds on their own branches (``dagger``), and the oracle-trigger rescue test on held-out points
(``rescue``; its statistics shared with Phase 2's, :mod:`vlashield.correction.rescues`)."""
