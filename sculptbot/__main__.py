import sys

from sculptbot.cli import main

sys.exit(main())
