"""`python -m moecare_tasks.cli`: the `moecare` command."""

import sys

from moecare_tasks.cli import main

sys.exit(main())
