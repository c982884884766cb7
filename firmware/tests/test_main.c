/* Runs every test case; exit status 1 when any failed. Arguments: substrings of test names. */
#include <string.h>

#include "ptest.h"

int ptest_failures;

int main(int argc, char **argv)
{
    const ptest_case *tables[] = {tests_motion, tests_core, tests_fuzz};
    int passed = 0, failed = 0;
    for (unsigned t = 0; t < sizeof(tables) / sizeof(tables[0]); t++) {
        for (const ptest_case *c = tables[t]; c->name; c++) {
            int selected = argc < 2;
            for (int i = 1; i < argc; i++) {
                selected |= strstr(c->name, argv[i]) != NULL;
            }
            if (!selected) {
                continue;
            }
            ptest_failures = 0;
            c->fn();
            if (ptest_failures) {
                failed++;
                printf("FAIL %s\n", c->name);
            } else {
                passed++;
                printf("ok   %s\n", c->name);
            }
        }
    }
    printf("%d passed, %d failed\n", passed, failed);
    return failed != 0;
}
