"""solenoid_bench: benchmarks through the real pipeline (simulator -> CAN -> service -> Zenoh -> subscriber)."""


def _version() -> str:
    # One place per package holds the version: its pyproject.toml, read back from the metadata.
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("solenoid-bench")
    except PackageNotFoundError:  # sources on sys.path without an install
        return "0+unknown"


__version__ = _version()
