"""The graph node's stages, each the one owner of its state (``../shared/STYLE.md`` §4). Pure: no Zenoh, no files."""
