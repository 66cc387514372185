"""Morphological traits from a segmented cloud: stem skeleton, the seed's indicators, leaf
area, grading and reports (docs/traits.md). Works on arrays; station/stages/traits.py is
the worker's adapter and `station analyze` the bring-your-own-cloud entry point."""
