from cftool.cli import main

main()
