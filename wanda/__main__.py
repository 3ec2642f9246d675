import sys

from wanda.cli import main

sys.exit(main())
