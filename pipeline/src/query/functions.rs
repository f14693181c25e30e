//! The list functions (`list_max`, `count_above`, `list_at`, `half`, ...): scalar UDFs
//! over the fixed-size list columns.

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int32Type, Int64Type, UInt8Type, UInt16Type, UInt32Type, UInt64Type,
};
use arrow_array::{Array, ArrayRef, Float64Array, Int64Array, UInt32Array};
use arrow_schema::DataType;
use datafusion::common::ScalarValue;
use datafusion::error::DataFusionError;
use datafusion::logical_expr::{ColumnarValue, ScalarFunctionArgs, ScalarUDF, ScalarUDFImpl, Signature, Volatility};
use std::sync::Arc;

type DfResult<T> = datafusion::error::Result<T>;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum ListOp {
    Max,
    Min,
    Mean,
    Sum,
    CountAbove,
    ArgMin,
    ArgMax,
    At,
    Half,
}

#[derive(Debug, PartialEq, Eq, Hash)]
struct ListFn {
    op: ListOp,
    name: &'static str,
    signature: Signature,
}

/// Every list function, ready to register.
pub fn udfs() -> Vec<ScalarUDF> {
    [
        (ListOp::Max, "list_max", 1),
        (ListOp::Min, "list_min", 1),
        (ListOp::Mean, "list_mean", 1),
        (ListOp::Sum, "list_sum", 1),
        (ListOp::CountAbove, "count_above", 2),
        (ListOp::ArgMin, "list_argmin", 1),
        (ListOp::ArgMax, "list_argmax", 1),
        (ListOp::At, "list_at", 2),
        (ListOp::Half, "half", 2),
    ]
    .into_iter()
    .map(|(op, name, args)| {
        ScalarUDF::new_from_impl(ListFn { op, name, signature: Signature::any(args, Volatility::Immutable) })
    })
    .collect()
}

fn item_type(t: &DataType) -> Option<&DataType> {
    match t {
        DataType::FixedSizeList(f, _) | DataType::List(f) | DataType::LargeList(f) => Some(f.data_type()),
        _ => None,
    }
}

fn plan_err(m: String) -> DataFusionError {
    DataFusionError::Plan(m)
}

impl ScalarUDFImpl for ListFn {
    fn name(&self) -> &str {
        self.name
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, args: &[DataType]) -> DfResult<DataType> {
        let item = item_type(&args[0]).ok_or_else(|| {
            plan_err(format!("{}: the first argument must be a list column, got {}", self.name, args[0]))
        })?;
        let numeric = item.is_numeric() || *item == DataType::Boolean;
        if !numeric && !matches!(self.op, ListOp::At | ListOp::Half) {
            return Err(plan_err(format!("{}: list items must be numbers or booleans, got {item}", self.name)));
        }
        if args.len() == 2 && !args[1].is_numeric() {
            return Err(plan_err(format!("{}: the second argument must be a number, got {}", self.name, args[1])));
        }
        Ok(match self.op {
            ListOp::Max | ListOp::Min | ListOp::Mean | ListOp::Sum => DataType::Float64,
            ListOp::CountAbove | ListOp::ArgMin | ListOp::ArgMax => DataType::Int64,
            ListOp::At => item.clone(),
            ListOp::Half => match &args[0] {
                DataType::FixedSizeList(f, n) if n % 2 == 0 => DataType::FixedSizeList(f.clone(), n / 2),
                DataType::FixedSizeList(_, n) => {
                    return Err(plan_err(format!("half: the list has an odd width {n}")));
                }
                _ => return Err(plan_err("half: only fixed-size lists (the two-hand columns) split in halves".into())),
            },
        })
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> DfResult<ColumnarValue> {
        let rows = args.number_rows;
        let list = args.args[0].clone().into_array(rows)?;
        let scalar = match args.args.get(1) {
            None => None,
            Some(ColumnarValue::Scalar(s)) => Some(scalar_f64(s)?),
            Some(ColumnarValue::Array(_)) => {
                return Err(plan_err(format!("{}: the second argument must be a constant", self.name)));
            }
        };
        let out = evaluate(self.op, &list, scalar)?;
        Ok(ColumnarValue::Array(out))
    }
}

fn scalar_f64(s: &ScalarValue) -> DfResult<f64> {
    let v = s.cast_to(&DataType::Float64)?;
    match v {
        ScalarValue::Float64(Some(x)) => Ok(x),
        _ => Err(plan_err(format!("expected a number, got {s}"))),
    }
}

/// Each row's (start, len) in the values array; `None` for a null row.
type Spans = Vec<Option<(usize, usize)>>;

fn spans(list: &ArrayRef) -> DfResult<(ArrayRef, Spans)> {
    let n = list.len();
    let valid = |i: usize| list.is_valid(i);
    match list.data_type() {
        DataType::FixedSizeList(_, w) => {
            let a = list.as_fixed_size_list();
            let w = *w as usize;
            Ok((a.values().clone(), (0..n).map(|i| valid(i).then_some(((a.offset() + i) * w, w))).collect()))
        }
        DataType::List(_) => Ok(offset_spans(list.as_list::<i32>())),
        DataType::LargeList(_) => Ok(offset_spans(list.as_list::<i64>())),
        other => Err(plan_err(format!("expected a list, got {other}"))),
    }
}

fn offset_spans<O: arrow_array::OffsetSizeTrait>(a: &arrow_array::GenericListArray<O>) -> (ArrayRef, Spans) {
    let o = a.value_offsets();
    let spans = (0..a.len()).map(|i| a.is_valid(i).then(|| (o[i].as_usize(), (o[i + 1] - o[i]).as_usize()))).collect();
    (a.values().clone(), spans)
}

/// Runs `f` over the items as f64 without copying the values array.
fn with_items<R>(values: &ArrayRef, f: impl Fn(&dyn Fn(usize) -> f64) -> R) -> DfResult<R> {
    macro_rules! prim {
        ($t:ty) => {{
            let v = values.as_primitive::<$t>().values();
            Ok(f(&|i| v[i] as f64))
        }};
    }
    match values.data_type() {
        DataType::Float32 => prim!(Float32Type),
        DataType::Float64 => prim!(Float64Type),
        DataType::UInt8 => prim!(UInt8Type),
        DataType::UInt16 => prim!(UInt16Type),
        DataType::UInt32 => prim!(UInt32Type),
        DataType::UInt64 => prim!(UInt64Type),
        DataType::Int32 => prim!(Int32Type),
        DataType::Int64 => prim!(Int64Type),
        DataType::Boolean => {
            let b = values.as_boolean();
            Ok(f(&|i| if b.value(i) { 1.0 } else { 0.0 }))
        }
        other => Err(plan_err(format!("list items of type {other} are not supported"))),
    }
}

fn evaluate(op: ListOp, list: &ArrayRef, arg: Option<f64>) -> DfResult<ArrayRef> {
    let (values, spans) = spans(list)?;
    match op {
        ListOp::At | ListOp::Half => return take_items(op, list, &values, &spans, arg.unwrap_or(0.0)),
        _ => {}
    }
    let threshold = arg.unwrap_or(0.0);
    with_items(&values, |get| -> ArrayRef {
        match op {
            ListOp::Max | ListOp::Min | ListOp::Mean | ListOp::Sum => {
                let out: Float64Array = spans
                    .iter()
                    .map(|s| {
                        let (start, len) = (*s)?;
                        let (mut best, mut sum, mut count) = (f64::NAN, 0.0, 0usize);
                        for i in start..start + len {
                            let x = get(i);
                            if x.is_nan() {
                                continue;
                            }
                            count += 1;
                            sum += x;
                            best = match op {
                                ListOp::Max if best.is_nan() || x > best => x,
                                ListOp::Min if best.is_nan() || x < best => x,
                                _ => best,
                            };
                        }
                        match op {
                            ListOp::Max | ListOp::Min => (count > 0).then_some(best),
                            ListOp::Mean => (count > 0).then(|| sum / count as f64),
                            _ => Some(sum),
                        }
                    })
                    .collect();
                Arc::new(out)
            }
            ListOp::CountAbove => {
                let out: Int64Array = spans
                    .iter()
                    .map(|s| s.map(|(start, len)| (start..start + len).filter(|&i| get(i) > threshold).count() as i64))
                    .collect();
                Arc::new(out)
            }
            _ => {
                let out: Int64Array = spans
                    .iter()
                    .map(|s| {
                        let (start, len) = (*s)?;
                        let mut best: Option<(usize, f64)> = None;
                        for i in start..start + len {
                            let x = get(i);
                            if x.is_nan() {
                                continue;
                            }
                            let better = match best {
                                None => true,
                                Some((_, b)) => {
                                    if op == ListOp::ArgMin {
                                        x < b
                                    } else {
                                        x > b
                                    }
                                }
                            };
                            if better {
                                best = Some((i - start, x));
                            }
                        }
                        best.map(|(i, _)| i as i64)
                    })
                    .collect();
                Arc::new(out)
            }
        }
    })
}

fn take_items(
    op: ListOp,
    list: &ArrayRef,
    values: &ArrayRef,
    spans: &[Option<(usize, usize)>],
    arg: f64,
) -> DfResult<ArrayRef> {
    let k = arg as i64;
    if arg.fract() != 0.0 || k < 0 {
        return Err(plan_err(format!("the index must be a whole number >= 0, got {arg}")));
    }
    let k = k as usize;
    match op {
        ListOp::At => {
            let idx: UInt32Array =
                spans.iter().map(|s| s.and_then(|(start, len)| (k < len).then_some((start + k) as u32))).collect();
            Ok(datafusion::arrow::compute::take(values.as_ref(), &idx, None)?)
        }
        _ => {
            let DataType::FixedSizeList(field, width) = list.data_type() else {
                return Err(plan_err("half: needs a fixed-size list".into()));
            };
            if k > 1 {
                return Err(plan_err(format!("half: 0 (left) or 1 (right), got {k}")));
            }
            let half = (*width / 2) as usize;
            let mut idx: Vec<u32> = Vec::with_capacity(spans.len() * half);
            for s in spans {
                let (start, _) = s.unwrap_or((0, 0));
                idx.extend((0..half).map(|j| (start + k * half + j) as u32));
            }
            let items = datafusion::arrow::compute::take(values.as_ref(), &UInt32Array::from(idx), None)?;
            let nulls = list.nulls().cloned();
            let out = arrow_array::FixedSizeListArray::try_new(field.clone(), half as i32, items, nulls)?;
            Ok(Arc::new(out))
        }
    }
}
