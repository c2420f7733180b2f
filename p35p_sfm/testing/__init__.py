"""What tests, benchmarks and the fuzzer share: problems with known truth, the public scenes and
their variants, and the checks every estimate must pass. Not needed to run the tool."""
