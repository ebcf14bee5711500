"""Views of a run beyond the HTML report: vigraph.viz.rerun_log logs it to Rerun (the optional
extra ``viz``; rerun is imported only in this package)."""
