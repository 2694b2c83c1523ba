"""Audio frontend: chirp design, matched-filter detection, first-path picking,
sub-sample timing and round association. Output: per-round arrival times."""
