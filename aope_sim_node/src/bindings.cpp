// Placeholder binding: replaced by the compiled AOPE core.
#include <pybind11/pybind11.h>
#define STRINGIFY(x) #x
#define MACRO_STRINGIFY(x) STRINGIFY(x)
namespace py = pybind11;
PYBIND11_MODULE(_core, m) {
    m.doc() = "AOPE compiled core (placeholder)";
    m.attr("__version__") = MACRO_STRINGIFY(AOPE_VERSION_INFO);
}
