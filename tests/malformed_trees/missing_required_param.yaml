# uses the test-only skill t_needs (registered by tests/test_tree_language.py): no real skill
# has a required parameter
tree: missing_required_param
root:
  sequence:
    children:
      - skill: t_needs
        with: {}
