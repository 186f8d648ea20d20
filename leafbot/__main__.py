import sys

from leafbot.cli import main

sys.exit(main())
