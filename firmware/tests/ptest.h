/* A minimal test framework: CHECK records a failure with file:line and goes on; the runner ends
 * with one line "N passed, N failed" (counted per test function). */
#ifndef PTEST_H
#define PTEST_H

#include <stdio.h>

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

#endif
