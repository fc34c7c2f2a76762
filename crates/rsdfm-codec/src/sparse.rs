//! Sparse maps (docs/wire-format.md §4.1): a `[C, Y, X]` map on the header's grid of which only some cells
//! are sent, as two table entries: `<map>.cells`, which cells, and `<map>.values` `[C, K]`, their values
//! in row-major cell order. The cells are a bitmap `[Y, X]` (dtype bits) or a list of the K flat cell
//! indices `r·X + c` (dtype u32, `[K]`, strictly increasing), whichever is smaller ([`cells_dtype`]).

use crate::grid::Grid;
use crate::quant::Dtype;
use crate::wire::TensorSpec;

/// Suffix of the entry that says which cells of a sparse map are sent.
pub const CELLS_SUFFIX: &str = ".cells";
/// Suffix of the entry that holds a sparse map's values `[C, K]`.
pub const VALUES_SUFFIX: &str = ".values";

/// The dtype of the cells of a sparse map with `count` of `grid_cells` cells sent: the index list (u32,
/// 4 bytes a cell) when it is smaller than the bitmap (bits, `⌈grid_cells / 8⌉` bytes), else the bitmap.
pub fn cells_dtype(grid_cells: usize, count: usize) -> Dtype {
    if count.saturating_mul(4) < grid_cells.div_ceil(8) {
        Dtype::U32
    } else {
        Dtype::Bits
    }
}

/// One sparse map of a message: where its two entries are in the table, and its sizes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SparseMap {
    /// The map's name, without the suffixes.
    pub name: String,
    /// Table index of `<name>.cells`.
    pub cells: usize,
    /// Table index of `<name>.values`.
    pub values: usize,
    /// Channels C.
    pub channels: usize,
    /// Cells sent, K.
    pub count: usize,
    /// `(Y, X)` of the header's grid.
    pub grid_shape: (usize, usize),
}

/// Why a table's sparse maps are malformed: a broken rule, or a map beyond the decoder's limits.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum Fault {
    Invalid(String),
    /// `what` is over the decoder's `limit`.
    Limit {
        what: String,
        limit: usize,
    },
}

/// The cells of a sparse map as sent: a bitmap over the grid, or the flat indices of the cells
/// (`Neither` for values of another dtype, which [`sparse_maps`] has already refused).
#[derive(Debug, Clone, Copy)]
pub(crate) enum Cells<'a> {
    Mask(&'a [bool]),
    Indices(&'a [u32]),
    Neither,
}

/// The sparse maps of a version-2 table, each checked against the table and the header's `grid`
/// (which is valid): both entries present, `<map>.values` a real `[C, K]` with C ≥ 1, `<map>.cells`
/// of [`cells_dtype`] — `[Y, X]` bits or `[K]` u32 — and the dense map `C·Y·X` within `max_elements`.
/// That a bitmap has K cells set is a payload check ([`check_cells`]).
pub(crate) fn sparse_maps(
    tensors: &[TensorSpec],
    grid: &Grid,
    max_elements: usize,
) -> Result<Vec<SparseMap>, Fault> {
    let index_of = |name: &str| tensors.iter().position(|t| t.name == name);
    let mut maps = Vec::new();
    for (values, spec) in tensors.iter().enumerate() {
        if spec.name == VALUES_SUFFIX || spec.name == CELLS_SUFFIX {
            return Err(Fault::Invalid(format!("'{}' names no sparse map before its suffix", spec.name)));
        }
        let Some(name) = spec.name.strip_suffix(VALUES_SUFFIX) else {
            if let Some(name) = spec.name.strip_suffix(CELLS_SUFFIX) {
                if index_of(&format!("{name}{VALUES_SUFFIX}")).is_none() {
                    return Err(Fault::Invalid(format!("'{}' has no '{name}{VALUES_SUFFIX}'", spec.name)));
                }
            }
            continue;
        };
        let cells = index_of(&format!("{name}{CELLS_SUFFIX}"))
            .ok_or_else(|| Fault::Invalid(format!("'{}' has no '{name}{CELLS_SUFFIX}'", spec.name)))?;
        maps.push(sparse_map(name, (cells, &tensors[cells]), (values, spec), grid, max_elements)?);
    }
    Ok(maps)
}

/// The sparse map `name` of entries `cells` and `values` (with their table indices), checked.
fn sparse_map(
    name: &str,
    (cells, cells_spec): (usize, &TensorSpec),
    (values, values_spec): (usize, &TensorSpec),
    grid: &Grid,
    max_elements: usize,
) -> Result<SparseMap, Fault> {
    let &[channels, count] = values_spec.shape.as_slice() else {
        return Err(Fault::Invalid(format!(
            "'{}' must be [C, K], not {:?}",
            values_spec.name, values_spec.shape
        )));
    };
    if !values_spec.dtype.is_real() || channels == 0 {
        return Err(Fault::Invalid(format!(
            "'{}' must hold real values (f32, f16, int8) in at least one channel, not {} {:?}",
            values_spec.name,
            values_spec.dtype.name(),
            values_spec.shape
        )));
    }
    let grid_shape = grid
        .shape()
        .map_err(|e| Fault::Invalid(format!("sparse map '{name}' needs the header grid's cells: {e}")))?;
    let grid_cells = grid_shape.0 * grid_shape.1;
    if channels.checked_mul(grid_cells).is_none_or(|n| n > max_elements) {
        return Err(Fault::Limit {
            what: format!(
                "sparse map '{name}' stands for a [{channels}, {}, {}] map of too many values",
                grid_shape.0, grid_shape.1
            ),
            limit: max_elements,
        });
    }
    let dtype = cells_dtype(grid_cells, count);
    let shape = match dtype {
        Dtype::U32 => vec![count],
        _ => vec![grid_shape.0, grid_shape.1],
    };
    if cells_spec.dtype != dtype || cells_spec.shape != shape {
        return Err(Fault::Invalid(format!(
            "'{}' is {} {:?}; {count} of {grid_cells} cells are sent as {} {shape:?}",
            cells_spec.name,
            cells_spec.dtype.name(),
            cells_spec.shape,
            dtype.name()
        )));
    }
    Ok(SparseMap { name: name.to_string(), cells, values, channels, count, grid_shape })
}

/// Checks the cells a sparse map sends: a bitmap with exactly K cells set, or K strictly increasing
/// indices of cells of the grid.
pub(crate) fn check_cells(map: &SparseMap, cells: Cells<'_>) -> Result<(), String> {
    let grid_cells = map.grid_shape.0 * map.grid_shape.1;
    match cells {
        Cells::Mask(mask) => {
            let set = mask.iter().filter(|&&c| c).count();
            if set != map.count {
                return Err(format!(
                    "'{}{CELLS_SUFFIX}' has {set} cells set, '{}{VALUES_SUFFIX}' holds {}",
                    map.name, map.name, map.count
                ));
            }
        }
        Cells::Indices(indices) => {
            if let Some(at) = indices.windows(2).position(|w| w[0] >= w[1]) {
                return Err(format!(
                    "'{}{CELLS_SUFFIX}' indices must increase strictly: {} then {} at {at}",
                    map.name,
                    indices[at],
                    indices[at + 1]
                ));
            }
            if let Some(&last) = indices.last().filter(|&&i| i as usize >= grid_cells) {
                return Err(format!(
                    "'{}{CELLS_SUFFIX}' index {last} is outside the grid's {grid_cells} cells",
                    map.name
                ));
            }
        }
        Cells::Neither => return Err(format!("'{}{CELLS_SUFFIX}' is neither bits nor u32", map.name)),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_smaller_form_is_chosen_and_ties_go_to_the_bitmap() {
        // 100 × 100 cells: a bitmap of 1250 bytes against 4 bytes a cell.
        assert_eq!(cells_dtype(10_000, 312), Dtype::U32); // 1248 bytes
        assert_eq!(cells_dtype(10_000, 313), Dtype::Bits); // 1252 bytes
        assert_eq!(cells_dtype(10_000, 0), Dtype::U32);
        assert_eq!(cells_dtype(8, 0), Dtype::U32); // 0 < 1
        assert_eq!(cells_dtype(1, 1), Dtype::Bits); // 4 > 1
        assert_eq!(cells_dtype(usize::MAX, usize::MAX), Dtype::Bits);
    }
}
