"""bpy-free core: volume I/O, model, trainer, asset format, evaluator, renderer, CLI."""
