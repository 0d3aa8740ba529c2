"""`python -m supergf COMMAND ...` is `supergf COMMAND ...`; under torchrun,
`torchrun --nproc_per_node=2 -m supergf train --config C ...` trains with DDP."""

import sys

from supergf.cli.main import main

if __name__ == "__main__":
    sys.exit(main())
