"""Private: pieces that exist only for speed. Each computes what the reference path
computes (tests compare them), is chosen at construction, and may change or go
without notice. docs/design.md lists what each buys in training and the private
torch/torchrl APIs it touches."""
