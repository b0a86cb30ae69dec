"""Policy: what runs a trained policy and nothing that trains one: the policy protocol and
artifact loaders, DMP primitives, blending strategies, skill sets, the skill-sequence policies
of baselines 1 and 2, the no-blend policy and the hand-over rule. Never imports
:mod:`pbhw.learning` (an import-linter contract in ``make lint``)."""
