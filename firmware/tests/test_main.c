/* Runs every test case; exit status 1 when any failed. Arguments: substrings of test names. */
#include "ptest.h"

int ptest_failures;

int main(int argc, char **argv)
{
    const ptest_case *tables[] = {tests_motion, tests_core, tests_fuzz};
    return ptest_main(tables, sizeof(tables) / sizeof(tables[0]), argc, argv);
}
