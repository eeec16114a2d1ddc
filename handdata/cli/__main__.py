from handdata.cli.app import main

main()
