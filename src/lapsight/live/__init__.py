"""The live training station: the processing loop and the web dashboard."""
