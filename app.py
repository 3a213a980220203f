"""python app.py [--kit PATH] [--data PATH] [--checkpoint FILE ...] [--model M:F ...] [--predictions NAME=FILE ...] [--host H] [--port P]: run the pvra-viz viewer."""

import sys

from pvra_viz.cli import main

if __name__ == "__main__":
    sys.exit(main(["app", *sys.argv[1:]]))
