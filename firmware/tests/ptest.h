/* A minimal test framework: CHECK records a failure with file:line and goes on; the runner ends
 * with one line "N passed, N failed" (counted per test function). */
#ifndef PTEST_H
#define PTEST_H

#include <stdio.h>
#include <string.h>

extern int ptest_failures; /* failures in the running test */

#define CHECK(cond)                                                                  \
    do {                                                                             \
        if (!(cond)) {                                                               \
            ptest_failures++;                                                        \
            fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond); \
        }                                                                            \
    } while (0)

#define CHECK_MSG(cond, ...)                                                   \
    do {                                                                       \
        if (!(cond)) {                                                         \
            ptest_failures++;                                                  \
            fprintf(stderr, "%s:%d: CHECK failed: %s: ", __FILE__, __LINE__, #cond); \
            fprintf(stderr, __VA_ARGS__);                                      \
            fputc('\n', stderr);                                               \
        }                                                                      \
    } while (0)

typedef struct {
    const char *name;
    void (*fn)(void);
} ptest_case;

/* Each test file defines one table, NULL-terminated. */
extern const ptest_case tests_core[];
extern const ptest_case tests_motion[];
extern const ptest_case tests_fuzz[];

/* Run the cases of n tables whose names contain one of the arguments (all without arguments);
 * prints "ok"/"FAIL" per case and the closing line. Returns the exit status. */
static inline int ptest_main(const ptest_case *const *tables, unsigned n, int argc, char **argv)
{
    int passed = 0, failed = 0;
    for (unsigned t = 0; t < n; t++) {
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

#endif
