"""``python -m stereotwin.synthetic``: the ``stereotwin-synth`` command."""

import sys

from stereotwin.synthetic.cli import main

sys.exit(main())
