"""Small utilities with no model in them: atomic files, output-path safety, signals, the heap,
argparse types."""
