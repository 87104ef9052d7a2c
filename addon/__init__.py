"""Everything that touches bpy lives in this package."""


def register() -> None:
    pass


def unregister() -> None:
    pass
