"""The policy and what it is made of around the stages: the schema (store keys → roles), the
normalizer, the canonical frame, the processor (raw arrays ⇄ model tensors) and ``EquiFormPolicy``."""
