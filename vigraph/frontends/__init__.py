"""Frontends: where feature tracks come from (simulator, KLT tracker, tracks.csv)."""
