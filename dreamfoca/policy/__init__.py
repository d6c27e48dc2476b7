"""The policy: a small VLA (transformer F + flow-matching action expert) with FOCA's future tokens."""
