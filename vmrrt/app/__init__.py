"""Applications built on both sides: ``plan`` on a scene, ``run`` (plan, execute, grade), the CLI, the
demo and its plots."""
