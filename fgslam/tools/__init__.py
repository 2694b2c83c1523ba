"""Input/output and plotting (no estimation maths here)."""
