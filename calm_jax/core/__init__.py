"""Layer 1, no model knowledge: numerics, pytree dataclasses, lane compaction, device sharding
and the fixed constants every layer may import."""
