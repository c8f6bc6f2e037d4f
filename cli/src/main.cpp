// polarig: the command-line client of polarigd. Everything lives in
// runPolarig (app.cpp) so tests can link it; see docs/cli.md.
#include <iostream>

#include "polarig/cli/app.h"

int main(int argc, char** argv) {
  return polarig::cli::runPolarig(argc, argv, std::cout, std::cerr);
}
