"""``python -m rwdr.report <sweep folder>``."""

import sys

from rwdr.report import main

sys.exit(main())
