/* main.c -- host harness for the imc2dof controller.
 *
 * Reads lines "r y" (reference and measured position in m) from stdin and writes one line "u"
 * (actuator voltage in V) per input line to stdout; blank lines are skipped.  "nan" and "inf"
 * are accepted, to exercise the non-finite input handling.  Used for the compile-and-compare
 * checks, the sanitizer run and the instruction count; not part of the DSP build.
 */
#include <stdio.h>
#include <stdlib.h>
#include "imc2dof.h"

int main(void)
{
    char line[512];
    imc2dof_state s;
    unsigned long n_line = 0;

    imc2dof_init(&s);
    while (fgets(line, (int) sizeof line, stdin) != NULL) {
        char *pos = line;
        char *end = line;
        double r;
        double y;
        float u;

        ++n_line;
        r = strtod(pos, &end);
        if (end == pos) {
            continue; /* blank line */
        }
        pos = end;
        y = strtod(pos, &end);
        if (end == pos) {
            fprintf(stderr, "main: line %lu: expected two numbers 'r y'\n", n_line);
            return 1;
        }
        u = imc2dof_step(&s, (float) r, (float) y);
        /* 9 significant digits read back exactly in float. */
        printf("%.9g\n", (double) u);
    }
    return 0;
}
