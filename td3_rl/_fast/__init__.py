"""Private: pieces that exist only for speed. Each computes what the reference path
computes, and may change without notice (docs/design.md lists them)."""
