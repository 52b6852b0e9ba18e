"""Test helpers shared by several test modules (not collected: no test_ prefix)."""
