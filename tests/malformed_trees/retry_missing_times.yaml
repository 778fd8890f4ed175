tree: retry_missing_times
root:
  retry:
    child: {skill: probe}
