tree: ensure_missing_cleanup
root:
  ensure:
    child: {skill: press}
