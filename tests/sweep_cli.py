"""The sweep command as the sweep's tests call it: in this process, only the sweep's module loaded."""

import rfjax.cli as cli


def main(monkeypatch, *args) -> int:
    """``rfjax sweep ARGS`` in this process; its exit status (the sibling commands' modules are not needed)."""
    monkeypatch.setattr(cli, "COMMANDS", {"sweep": cli.COMMANDS["sweep"]})
    return cli.main(["sweep", *map(str, args)])
