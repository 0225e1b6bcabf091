from sb3_stream.cli import main

main()
