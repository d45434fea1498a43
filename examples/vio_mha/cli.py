"""The pipeline sub-commands (generate, train, evaluate, uncertainty, demo); filled in by part 2."""


def add_pipeline_commands(sub) -> None:
    return None
