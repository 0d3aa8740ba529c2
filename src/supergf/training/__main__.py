"""`python -m supergf.training --config C [key=value ...] [--resume]`, also under torchrun:
`torchrun --nproc_per_node=2 -m supergf.training --config C ...` trains with DDP."""

import sys

from supergf.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
