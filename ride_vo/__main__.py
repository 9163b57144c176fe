import sys

from ride_vo.cli import main

sys.exit(main())
