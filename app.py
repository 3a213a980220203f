"""python app.py [--kit PATH] [--data PATH] [--host H] [--port P]: run the pvra-viz viewer."""

import sys

from pvra_viz.cli import main

if __name__ == "__main__":
    sys.exit(main(["app", *sys.argv[1:]]))
