"""Scoring: the metrics of one result, set metrics of shape spaces, the compare-spaces report,
figure tables."""
